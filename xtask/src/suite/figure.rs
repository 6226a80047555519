//! The figures of a suite target: `returns.png` (the final return per task and method, with
//! the paper's mean where it has one) and `curves.png` (training-episode returns while
//! finetuning).

use std::path::Path;

use anyhow::Result;

type Boxed = Box<dyn std::error::Error>;
use plotters::prelude::*;

use super::stats::mean_se;
use super::summary::Results;
use super::{Domain, Target};
use crate::plot::{self, Mark};

/// A figure's drawing function: the file, the target, its domains, the runs, and the
/// finetuning budget in environment steps.
pub(crate) type Draw = fn(&Path, &Target, &[Domain], &Results, f64) -> Result<()>;

/// Each method's colour, the same in every figure of every target (matplotlib's `tab10`).
const COLOURS: &[(&str, RGBColor)] = &[
    ("midl", RGBColor(31, 119, 180)),
    ("ump", RGBColor(255, 127, 14)),
    ("oracle", RGBColor(44, 160, 44)),
    ("euclid", RGBColor(214, 39, 40)),
    ("disagreement", RGBColor(148, 103, 189)),
    ("cic", RGBColor(140, 86, 75)),
    ("aps", RGBColor(227, 119, 194)),
    ("diayn", RGBColor(127, 127, 127)),
    // MIDL's ablations (`reproduce ablations`): tab10's last colour, then tab20's light ones.
    ("midl-beta0", RGBColor(23, 190, 207)),
    ("midl-no-mixture", RGBColor(174, 199, 232)),
    ("midl-uniform", RGBColor(255, 187, 120)),
    ("midl-z2", RGBColor(152, 223, 138)),
    ("midl-z8", RGBColor(197, 176, 213)),
];

/// The colour of `method` (olive for one the table does not list).
fn colour(method: &str) -> RGBColor {
    COLOURS
        .iter()
        .find(|c| c.0 == method)
        .map_or(RGBColor(188, 189, 34), |c| c.1)
}

/// Panel size, and the band above the panels for the title and the legend.
const PANEL: (u32, u32) = (360, 270);
const TITLE_BAND: u32 = 44;
const LEGEND_BAND: u32 = 36;
const COLUMNS: usize = 4;

/// The smallest round number (1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6 or 8 times a power of ten, from
/// 1 up) at or above `x`.
fn round_up(x: f64) -> f64 {
    if x.is_nan() || x <= 1.0 {
        return 1.0;
    }
    let p = 10f64.powf(x.log10().floor());
    [1.0, 1.2, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0]
        .iter()
        .map(|m| m * p)
        .find(|&v| v >= x)
        .unwrap_or(10.0 * p)
}

/// The figure's frame: white, a title, a legend, and one area per task.
fn frame<'a>(
    root: &plot::Area<'a>,
    heading: &str,
    legend: &[(Mark, &str)],
    panels: usize,
) -> std::result::Result<Vec<plot::Area<'a>>, Boxed> {
    root.fill(&WHITE)?;
    let (top, grid) = root.split_vertically(TITLE_BAND + LEGEND_BAND);
    let (title, band) = top.split_vertically(TITLE_BAND);
    plot::title(&title, heading)?;
    plot::legend(&band, legend)?;
    let rows = panels.div_ceil(COLUMNS);
    Ok(grid.split_evenly((rows, COLUMNS)))
}

/// The figure's size for `panels` panels.
fn size(panels: usize) -> (u32, u32) {
    let rows = panels.div_ceil(COLUMNS) as u32;
    (
        PANEL.0 * COLUMNS as u32,
        TITLE_BAND + LEGEND_BAND + PANEL.1 * rows,
    )
}

fn seeds_text(results: &Results) -> String {
    let seeds = results.finetuned.values().map(Vec::len).max().unwrap_or(0);
    format!("{seeds} seed{}", if seeds == 1 { "" } else { "s" })
}

/// Writes `returns.png`: a title and a legend across the top, then one panel per task (titled
/// `domain / task`) with a bar per method (the mean final return over seeds, a whisker of ±
/// one standard error) and a black dash at the paper's mean where it has one.
///
/// # Errors
/// When the font cannot be loaded ([`crate::plot::load_font`]) or the file cannot be written.
pub(crate) fn draw_returns(
    path: &Path,
    target: &Target,
    domains: &[Domain],
    results: &Results,
    _finetune_steps: f64,
) -> Result<()> {
    plot::load_font()?;
    let tasks: Vec<(&str, &str)> = domains
        .iter()
        .flat_map(|d| d.tasks.iter().map(|t| (d.name.as_str(), t.as_str())))
        .collect();
    let root = BitMapBackend::new(path, size(tasks.len())).into_drawing_area();
    let err = |e: Boxed| anyhow::anyhow!("drawing {}: {e}", path.display());
    let mut legend: Vec<(Mark, &str)> = target
        .columns
        .iter()
        .map(|c| (Mark::Bar(colour(c.name)), c.label))
        .collect();
    if target.published.is_some() {
        legend.push((Mark::Line(BLACK, 3), "the paper's mean"));
    }
    let heading = format!(
        "{}: final evaluation return, mean ± standard error over {}",
        target.name,
        seeds_text(results)
    );
    let areas = frame(&root, &heading, &legend, tasks.len()).map_err(err)?;
    let k = target.columns.len() as f64;
    for (&(domain, task), area) in tasks.iter().zip(&areas) {
        let bars: Vec<Option<(f64, f64)>> = target
            .columns
            .iter()
            .map(|c| {
                let v: Vec<f64> = results
                    .runs(domain, task, c.name)
                    .iter()
                    .map(|f| f.eval_return)
                    .collect();
                (!v.is_empty()).then(|| mean_se(&v))
            })
            .collect();
        let published: Vec<Option<f64>> = target
            .columns
            .iter()
            .map(|c| Some(target.published?.cell(domain, task, c.name)?.0))
            .collect();
        let top = bars
            .iter()
            .flatten()
            .map(|(m, se)| m + se)
            .chain(published.iter().flatten().copied())
            .fold(0.0f64, f64::max);
        let mut chart = ChartBuilder::on(area)
            .margin(8)
            .margin_right(18)
            .caption(
                format!("{domain} / {task}"),
                plot::text(plot::PANEL_TITLE_SIZE),
            )
            .x_label_area_size(28)
            .y_label_area_size(52)
            .build_cartesian_2d(-0.5..k - 0.5, 0.0..round_up(top * 1.05))
            .map_err(|e| err(e.into()))?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .light_line_style(RGBColor(235, 235, 235))
            .bold_line_style(RGBColor(215, 215, 215))
            .x_labels(0)
            .y_labels(6)
            .y_label_formatter(&|y| plot::number_label(*y))
            .label_style(plot::text(plot::TICK_SIZE))
            .axis_desc_style(plot::text(plot::LABEL_SIZE))
            .x_desc("method (the legend's order)")
            .y_desc("final return")
            .draw()
            .map_err(|e| err(e.into()))?;
        for (i, (bar, c)) in bars.iter().zip(target.columns).enumerate() {
            let x = i as f64;
            if let Some((mean, se)) = *bar {
                let fill = colour(c.name);
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(x - 0.38, 0.0), (x + 0.38, mean)],
                        fill.filled(),
                    )))
                    .map_err(|e| err(e.into()))?;
                if se > 0.0 {
                    let whisker = BLACK.stroke_width(1);
                    let lines = [
                        vec![(x, mean - se), (x, mean + se)],
                        vec![(x - 0.15, mean - se), (x + 0.15, mean - se)],
                        vec![(x - 0.15, mean + se), (x + 0.15, mean + se)],
                    ];
                    chart
                        .draw_series(lines.into_iter().map(|l| PathElement::new(l, whisker)))
                        .map_err(|e| err(e.into()))?;
                }
            }
            if let Some(p) = published[i] {
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![(x - 0.45, p), (x + 0.45, p)],
                        BLACK.stroke_width(3),
                    )))
                    .map_err(|e| err(e.into()))?;
            }
        }
    }
    root.present().map_err(|e| err(e.into()))?;
    Ok(())
}

/// Writes `curves.png`: a title and a legend across the top, then one panel per task (titled
/// `domain / task`) of the training-episode return against environment steps (0 to
/// `finetune_steps`), mean over seeds, one line per method.
///
/// # Errors
/// When the font cannot be loaded ([`crate::plot::load_font`]) or the file cannot be written.
pub(crate) fn draw_curves(
    path: &Path,
    target: &Target,
    domains: &[Domain],
    results: &Results,
    finetune_steps: f64,
) -> Result<()> {
    plot::load_font()?;
    let tasks: Vec<(&str, &str)> = domains
        .iter()
        .flat_map(|d| d.tasks.iter().map(|t| (d.name.as_str(), t.as_str())))
        .collect();
    let root = BitMapBackend::new(path, size(tasks.len())).into_drawing_area();
    let err = |e: Boxed| anyhow::anyhow!("drawing {}: {e}", path.display());
    let legend: Vec<(Mark, &str)> = target
        .columns
        .iter()
        .map(|c| (Mark::Line(colour(c.name), 3), c.label))
        .collect();
    let heading = format!(
        "{}: training-episode return while finetuning, mean over {}",
        target.name,
        seeds_text(results)
    );
    let areas = frame(&root, &heading, &legend, tasks.len()).map_err(err)?;
    for (&(domain, task), area) in tasks.iter().zip(&areas) {
        // Each method's mean curve over the seeds, as far as every seed's goes.
        let lines: Vec<(RGBColor, Vec<(f64, f64)>)> = target
            .columns
            .iter()
            .filter_map(|c| {
                let runs = results.runs(domain, task, c.name);
                let n = runs.iter().map(|r| r.curve.len()).min()?;
                let line = (0..n)
                    .map(|i| {
                        let x = runs[0].curve[i].0;
                        let y = runs.iter().map(|r| r.curve[i].1).sum::<f64>() / runs.len() as f64;
                        (x, y)
                    })
                    .collect();
                Some((colour(c.name), line))
            })
            .collect();
        let top = lines
            .iter()
            .flat_map(|l| l.1.iter().map(|p| p.1))
            .fold(0.0f64, f64::max);
        let mut chart = ChartBuilder::on(area)
            .margin(8)
            .margin_right(18)
            .caption(
                format!("{domain} / {task}"),
                plot::text(plot::PANEL_TITLE_SIZE),
            )
            .x_label_area_size(40)
            .y_label_area_size(52)
            .build_cartesian_2d(0.0..finetune_steps, 0.0..round_up(top * 1.05))
            .map_err(|e| err(e.into()))?;
        chart
            .configure_mesh()
            .light_line_style(RGBColor(235, 235, 235))
            .bold_line_style(RGBColor(215, 215, 215))
            .x_labels(6)
            .y_labels(6)
            .x_label_formatter(&|x| plot::steps_label(*x))
            .y_label_formatter(&|y| plot::number_label(*y))
            .label_style(plot::text(plot::TICK_SIZE))
            .axis_desc_style(plot::text(plot::LABEL_SIZE))
            .x_desc("environment steps")
            .y_desc("episode return")
            .draw()
            .map_err(|e| err(e.into()))?;
        for (c, line) in lines {
            chart
                .draw_series(LineSeries::new(line, c.stroke_width(2)))
                .map_err(|e| err(e.into()))?;
        }
    }
    root.present().map_err(|e| err(e.into()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axes_end_at_a_round_number() {
        assert_eq!(round_up(0.0), 1.0);
        assert_eq!(round_up(f64::NAN), 1.0);
        assert_eq!(round_up(3.2), 4.0);
        assert_eq!(round_up(10.0), 10.0);
        assert_eq!(round_up(1040.0), 1200.0);
        assert_eq!(round_up(180.0), 200.0);
    }

    #[test]
    fn every_method_of_every_target_has_its_own_colour() {
        for t in super::super::TARGETS.iter() {
            for c in t.columns {
                assert!(COLOURS.iter().any(|x| x.0 == c.name), "{}", c.name);
            }
        }
        for (i, a) in COLOURS.iter().enumerate() {
            assert!(COLOURS[..i].iter().all(|b| b.1 != a.1), "{}", a.0);
        }
    }
}
