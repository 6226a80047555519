//! What the figures of the xtask share: their font, text sizes, and a legend row.
//!
//! Text is drawn by plotters' `ab_glyph` backend (pure Rust: no system font library, no
//! installed font) with DejaVu Sans, which lies in `xtask/fonts/` with its licence (the Bitstream
//! Vera licence, which allows redistribution with software), so a figure renders the same on a
//! fresh clone on any machine. [`load_font`] must run before anything draws text; a figure's
//! `draw` function calls it first, and a missing or broken font file is an error that names it.

use std::fs;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{anyhow, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{register_font, FontStyle};

/// The family name every figure's text uses; [`load_font`] registers the font under it.
pub const FONT: &str = "sans-serif";

/// Text sizes in pixels.
pub const TITLE_SIZE: u32 = 22;
pub const PANEL_TITLE_SIZE: u32 = 16;
pub const LABEL_SIZE: u32 = 14;
pub const TICK_SIZE: u32 = 12;

/// The font file, committed with the repository.
pub fn font_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fonts")
        .join("DejaVuSans.ttf")
}

/// Registers the figures' font with plotters under [`FONT`], once per process.
///
/// # Errors
/// When the font file cannot be read or is not a TrueType font.
pub fn load_font() -> Result<()> {
    static LOADED: OnceLock<Result<(), String>> = OnceLock::new();
    LOADED
        .get_or_init(|| register(FONT, &font_path()).map_err(|e| format!("{e:#}")))
        .clone()
        .map_err(|e| anyhow!(e))
}

/// Reads the font at `path` and registers it under `family`. The bytes live as long as the
/// process, as plotters' font table needs.
fn register(family: &str, path: &Path) -> Result<()> {
    let bytes = fs::read(path).with_context(|| {
        format!(
            "reading the figures' font {}: it is part of the repository (restore it with \
             `git checkout -- xtask/fonts`)",
            path.display()
        )
    })?;
    let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
    register_font(family, FontStyle::Normal, bytes)
        .map_err(|_| anyhow!("{} is not a TrueType or OpenType font", path.display()))
}

/// Black text of `size` pixels in the figures' font.
pub fn text(size: u32) -> TextStyle<'static> {
    TextStyle::from((FONT, size).into_font()).color(&BLACK)
}

/// Draws `title` centred in `area` (a band across the top of the figure).
pub fn title(area: &Area<'_>, title: &str) -> DrawResult {
    let (w, h) = area.dim_in_pixel();
    area.draw(&Text::new(
        title.to_string(),
        (w as i32 / 2, h as i32 / 2),
        text(TITLE_SIZE).pos(Pos::new(HPos::Center, VPos::Center)),
    ))?;
    Ok(())
}

/// What a legend entry shows before its label.
#[derive(Debug, Clone, Copy)]
pub enum Mark {
    /// A line of this colour and width, as a series is drawn.
    Line(RGBColor, u32),
    /// A filled dot of this colour, as visited states are drawn.
    Dot(RGBColor),
    /// An arrow of this colour and width.
    Arrow(RGBColor, u32),
    /// A filled box of this colour, as a bar is drawn.
    Bar(RGBColor),
}

/// A drawing area of the bitmap backend, as the figures use.
pub type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// The error type of plotters' bitmap drawing calls, boxed.
pub type DrawResult = std::result::Result<(), Box<dyn std::error::Error>>;

/// Draws `entries` in one row, centred in `area` (a band across the figure).
pub fn legend(area: &Area<'_>, entries: &[(Mark, &str)]) -> DrawResult {
    const MARK: i32 = 28;
    const GAP: i32 = 8;
    const SPACING: i32 = 28;
    let style = text(LABEL_SIZE);
    let mut widths = Vec::with_capacity(entries.len());
    for (_, label) in entries {
        widths.push(area.estimate_text_size(label, &style)?.0 as i32);
    }
    let total: i32 = widths.iter().map(|w| MARK + GAP + w).sum::<i32>()
        + SPACING * (entries.len() as i32 - 1).max(0);
    let (w, h) = area.dim_in_pixel();
    let mid = h as i32 / 2;
    let mut x = (w as i32 - total).max(0) / 2;
    for ((mark, label), width) in entries.iter().zip(widths) {
        match *mark {
            Mark::Line(colour, stroke) => {
                area.draw(&PathElement::new(
                    vec![(x, mid), (x + MARK, mid)],
                    colour.stroke_width(stroke),
                ))?;
            }
            Mark::Dot(colour) => {
                area.draw(&Circle::new((x + MARK / 2, mid), 5, colour.filled()))?;
            }
            Mark::Bar(colour) => {
                area.draw(&Rectangle::new(
                    [(x + 4, mid - 7), (x + MARK - 4, mid + 7)],
                    colour.filled(),
                ))?;
            }
            Mark::Arrow(colour, stroke) => {
                let style = colour.stroke_width(stroke);
                let tip = (x + MARK, mid);
                area.draw(&PathElement::new(vec![(x, mid), tip], style))?;
                for dy in [-6, 6] {
                    area.draw(&PathElement::new(vec![tip, (tip.0 - 8, mid + dy)], style))?;
                }
            }
        }
        area.draw(&Text::new(
            label.to_string(),
            (x + MARK + GAP, mid),
            style.pos(Pos::new(HPos::Left, VPos::Center)),
        ))?;
        x += MARK + GAP + width + SPACING;
    }
    Ok(())
}

/// A tick label for a coordinate: at most two decimals, no trailing zeros (`-20`, `0.5`, `1.25`).
pub fn number_label(x: f64) -> String {
    let s = format!("{x:.2}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".to_owned()
    } else {
        s.to_owned()
    }
}

/// A tick label for a step count: `0`, `500`, `2.5k`, `10k`, `1.5M`.
pub fn steps_label(x: f64) -> String {
    let (value, suffix) = if x.abs() >= 1e6 {
        (x / 1e6, "M")
    } else if x.abs() >= 1e3 {
        (x / 1e3, "k")
    } else {
        (x, "")
    };
    let mut s = format!("{value:.1}");
    if s.ends_with(".0") {
        s.truncate(s.len() - 2);
    }
    s + suffix
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_committed_font_loads() {
        load_font().unwrap();
        // A second call is answered from the first.
        load_font().unwrap();
    }

    #[test]
    fn a_missing_or_broken_font_is_an_error_naming_the_file() {
        let dir = std::env::temp_dir().join(format!("xtask-font-test-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let missing = dir.join("NoSuchFont.ttf");
        let err = format!("{:#}", register("test-missing", &missing).unwrap_err());
        assert!(
            err.contains("NoSuchFont.ttf") && err.contains("git checkout"),
            "{err}"
        );
        let broken = dir.join("Broken.ttf");
        fs::write(&broken, b"not a font").unwrap();
        let err = format!("{:#}", register("test-broken", &broken).unwrap_err());
        assert!(
            err.contains("Broken.ttf") && err.contains("not a TrueType"),
            "{err}"
        );
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn number_labels_drop_trailing_zeros() {
        let labels: Vec<String> = [-20.0, 0.0, -0.001, 0.5, 1.25, 2.0 / 3.0]
            .into_iter()
            .map(number_label)
            .collect();
        assert_eq!(labels, ["-20", "0", "0", "0.5", "1.25", "0.67"]);
    }

    #[test]
    fn step_labels_are_short() {
        let labels: Vec<String> = [0.0, 500.0, 2500.0, 10_000.0, 1_500_000.0]
            .into_iter()
            .map(steps_label)
            .collect();
        assert_eq!(labels, ["0", "500", "2.5k", "10k", "1.5M"]);
    }
}
