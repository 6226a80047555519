//! The toy's figure: one panel per experiment (seed 0), drawn with plotters' bitmap backend.
//!
//! A title and a legend run across the top. Each panel, titled with its experiment's row of the
//! summary, shows the plane around the origin (position x and y, with tick values) with the
//! quadrant axes; the true wind field as small light grey arrows; the states each skill visited
//! as dots in the skill's colour (`z'` in grey); and, in each quadrant, the true wind as a thick
//! dark grey arrow with the learned wind of every member matched nearest to it drawn over it in
//! the member's colour (member `k` shares skill `k`'s colour). Text uses the font of
//! [`crate::plot`].

use std::path::Path;

use anyhow::{Context, Result};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use crate::plot::{self, Mark};

/// One panel's data.
#[derive(Debug, Clone)]
pub struct Panel {
    /// The panel's title: the experiment's row label.
    pub title: String,
    /// True winds, quadrants I to IV.
    pub true_winds: Vec<[f64; 2]>,
    /// Each member's learned wind.
    pub learned: Vec<[f64; 2]>,
    /// Visited states: (skill, x, y); the largest skill is `z'` when it acts.
    pub visits: Vec<(usize, f64, f64)>,
}

/// Colours of skills and members 0, 1, 2, 3 (then repeating); `z'` is grey.
pub const SKILL_COLOURS: [RGBColor; 4] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
];
const GREY: RGBColor = RGBColor(150, 150, 150);
const FIELD: RGBColor = RGBColor(200, 200, 200);
const TRUE_WIND: RGBColor = RGBColor(90, 90, 90);
/// A panel's size in pixels: its plotting area is about square.
const PANEL: (u32, u32) = (400, 430);
const COLUMNS: usize = 4;
/// The bands above the panels: the title, then the legend.
const TITLE_BAND: u32 = 44;
const LEGEND_BAND: u32 = 36;

fn colour(skill: usize, num_members: usize) -> RGBColor {
    if skill >= num_members {
        GREY
    } else {
        SKILL_COLOURS[skill % SKILL_COLOURS.len()]
    }
}

/// Writes the figure as a PNG.
///
/// # Errors
/// When the font cannot be loaded ([`plot::load_font`]) or the file cannot be written.
pub fn draw(path: &Path, panels: &[Panel]) -> Result<()> {
    plot::load_font()?;
    let columns = panels.len().clamp(1, COLUMNS);
    let rows = panels.len().div_ceil(COLUMNS).max(1);
    let size = (
        PANEL.0 * columns as u32,
        TITLE_BAND + LEGEND_BAND + PANEL.1 * rows as u32,
    );
    let root = BitMapBackend::new(path, size).into_drawing_area();
    let err = |e: String| anyhow::anyhow!("drawing {}: {e}", path.display());
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let (top, grid) = root.split_vertically(TITLE_BAND + LEGEND_BAND);
    let (title, legend) = top.split_vertically(TITLE_BAND);
    plot::title(
        &title,
        "Quadrant-wind toy, seed 0: the learned wind of each member against the true winds",
    )
    .map_err(|e| err(e.to_string()))?;
    let mut entries: Vec<(Mark, String)> = SKILL_COLOURS
        .iter()
        .enumerate()
        .map(|(k, &c)| (Mark::Dot(c), format!("skill & member {}", k + 1)))
        .collect();
    entries.push((Mark::Dot(GREY), "z' (exploration)".into()));
    entries.push((Mark::Arrow(TRUE_WIND, 4), "true wind".into()));
    entries.push((
        Mark::Arrow(SKILL_COLOURS[0], 2),
        "learned wind (member's colour)".into(),
    ));
    entries.push((Mark::Arrow(FIELD, 1), "wind field".into()));
    let entries: Vec<(Mark, &str)> = entries.iter().map(|(m, l)| (*m, l.as_str())).collect();
    plot::legend(&legend, &entries).map_err(|e| err(e.to_string()))?;
    let areas = grid.split_evenly((rows, columns));
    for (panel, area) in panels.iter().zip(&areas) {
        draw_panel(area, panel).map_err(|e| err(e.to_string()))?;
    }
    root.present()
        .map_err(|e| err(e.to_string()))
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

fn draw_panel(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    panel: &Panel,
) -> Result<(), Box<dyn std::error::Error>> {
    // The view: the 98th percentile of the visited coordinates, at least 1.5.
    let mut extent: Vec<f64> = panel
        .visits
        .iter()
        .map(|&(_, x, y)| x.abs().max(y.abs()))
        .collect();
    extent.sort_by(f64::total_cmp);
    let half = extent
        .get(extent.len() * 98 / 100)
        .copied()
        .unwrap_or(1.5)
        .max(1.5)
        * 1.05;
    let mut chart: Chart = ChartBuilder::on(area)
        .margin(8)
        .margin_right(16)
        .caption(&panel.title, plot::text(plot::PANEL_TITLE_SIZE))
        .x_label_area_size(40)
        .y_label_area_size(48)
        .build_cartesian_2d(-half..half, -half..half)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_labels(7)
        .y_labels(7)
        .x_label_formatter(&|v| plot::number_label(*v))
        .y_label_formatter(&|v| plot::number_label(*v))
        .label_style(plot::text(plot::TICK_SIZE))
        .axis_desc_style(plot::text(plot::LABEL_SIZE))
        .x_desc("position x")
        .y_desc("position y")
        .draw()?;
    let plot = chart.plotting_area();
    plot.draw(&Rectangle::new(
        [(-half, -half), (half, half)],
        ShapeStyle::from(&BLACK).stroke_width(1),
    ))?;
    plot.draw(&PathElement::new(
        vec![(-half, 0.0), (half, 0.0)],
        GREY.stroke_width(1),
    ))?;
    plot.draw(&PathElement::new(
        vec![(0.0, -half), (0.0, half)],
        GREY.stroke_width(1),
    ))?;

    // The true wind field.
    let k = panel.learned.len();
    let scale = 0.35 * half / 0.2828;
    let grid = 6;
    for i in 0..grid {
        for j in 0..grid {
            let x = -half + (i as f64 + 0.5) * 2.0 * half / grid as f64;
            let y = -half + (j as f64 + 0.5) * 2.0 * half / grid as f64;
            let w = panel.true_winds[quadrant(x, y)];
            arrow(
                &mut chart,
                (x, y),
                (w[0] * scale * 0.3, w[1] * scale * 0.3),
                FIELD,
                1,
            )?;
        }
    }

    // The visited states.
    chart.draw_series(
        panel
            .visits
            .iter()
            .map(|&(z, x, y)| Circle::new((x, y), 1, colour(z, k).mix(0.5).filled())),
    )?;

    // True and learned winds, each member drawn in the quadrant whose wind it is closest to.
    let centres = [(0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5), (0.5, -0.5)];
    for (q, w) in panel.true_winds.iter().enumerate() {
        let c = (centres[q].0 * half, centres[q].1 * half);
        arrow(&mut chart, c, (w[0] * scale, w[1] * scale), TRUE_WIND, 7)?;
    }
    for (m, w) in panel.learned.iter().enumerate() {
        let q = (0..panel.true_winds.len())
            .min_by(|&a, &b| {
                dist(panel.true_winds[a], *w).total_cmp(&dist(panel.true_winds[b], *w))
            })
            .unwrap_or(0);
        let c = (centres[q].0 * half, centres[q].1 * half);
        arrow(&mut chart, c, (w[0] * scale, w[1] * scale), colour(m, k), 3)?;
    }
    Ok(())
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// The quadrant of a point, as midl-envs numbers them (zero counts as positive).
fn quadrant(x: f64, y: f64) -> usize {
    match (x >= 0.0, y >= 0.0) {
        (true, true) => 0,
        (false, true) => 1,
        (false, false) => 2,
        (true, false) => 3,
    }
}

/// An arrow from `from` along `d`, with a head of two short strokes.
fn arrow(
    chart: &mut Chart,
    from: (f64, f64),
    d: (f64, f64),
    colour: RGBColor,
    width: u32,
) -> Result<(), Box<dyn std::error::Error>> {
    let tip = (from.0 + d.0, from.1 + d.1);
    let len = (d.0 * d.0 + d.1 * d.1).sqrt();
    if len == 0.0 {
        return Ok(());
    }
    let style = colour.stroke_width(width);
    let plot = chart.plotting_area();
    plot.draw(&PathElement::new(vec![from, tip], style))?;
    let (ux, uy) = (d.0 / len, d.1 / len);
    let head = 0.3 * len;
    for angle in [0.45f64, -0.45] {
        let (c, s) = (angle.cos(), angle.sin());
        let back = (-(ux * c - uy * s) * head, -(ux * s + uy * c) * head);
        plot.draw(&PathElement::new(
            vec![tip, (tip.0 + back.0, tip.1 + back.1)],
            style,
        ))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_a_png_with_its_text() {
        let dir = std::env::temp_dir().join(format!("midl-figure-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("toy.png");
        let winds = vec![[0.2, 0.2], [-0.2, 0.2], [-0.2, -0.2], [0.2, -0.2]];
        let panel = Panel {
            title: "MIDL + EM, winds at 0°, 100°, 225° and 300°".into(),
            true_winds: winds.clone(),
            learned: vec![winds[2], winds[0], winds[0], [0.1, -0.25]],
            visits: (0..200)
                .map(|i| {
                    (
                        i % 5,
                        (i as f64 * 0.37).sin() * 2.0,
                        (i as f64 * 0.11).cos() * 2.0,
                    )
                })
                .collect(),
        };
        draw(&path, &[panel.clone(), panel]).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
