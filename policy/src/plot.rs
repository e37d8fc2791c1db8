//! The loss curve of a training run, as SVG written by hand: a log loss axis against the
//! step, a few ticks with labels, one polyline per series, dashed horizontal reference
//! lines (the trivial predictor's score) and a legend. SVG text is laid
//! out by the viewer, so no font file and no plotting library are needed (`policy`
//! links neither).

use crate::checkpoint::LossPoint;
use anyhow::{Context, Result};
use std::fmt::Write as _;
use std::path::Path;

/// One line of a chart: its legend label, an SVG colour and its (x, y) points.
struct Series {
    label: String,
    colour: &'static str,
    points: Vec<(f64, f64)>,
}

/// A horizontal dashed line across the whole chart at `y`, with a legend entry.
struct Reference {
    label: String,
    colour: &'static str,
    y: f64,
}

/// Writes the losses of `history` to `path`: training and validation with z from the
/// posterior (L1 + w·KL), validation L1 at z = 0, and the copy-current-joints L1 as a
/// dashed line (the last point's; it is the same at every point). Nothing when the
/// history is empty.
pub fn loss_curve(path: &Path, history: &[LossPoint]) -> Result<()> {
    if history.is_empty() {
        return Ok(());
    }
    let of = |f: fn(&LossPoint) -> Option<f64>| -> Vec<(f64, f64)> {
        history
            .iter()
            .filter_map(|p| f(p).map(|v| (p.step as f64, v)))
            .collect()
    };
    let series = [
        Series {
            label: "train (L1 + w·KL)".into(),
            colour: "blue",
            points: of(|p| Some(p.train_loss)),
        },
        Series {
            label: "validation (L1 + w·KL)".into(),
            colour: "red",
            points: of(|p| p.val_loss),
        },
        Series {
            label: "validation L1, z = 0".into(),
            colour: "darkorange",
            points: of(|p| p.val_l1_z0),
        },
    ];
    let refs: Vec<Reference> = history
        .iter()
        .rev()
        .find_map(|p| p.baseline_l1)
        .map(|y| Reference {
            label: "copy current joints, L1".into(),
            colour: "gray",
            y,
        })
        .into_iter()
        .collect();
    let svg = chart(
        "ACT training loss (w = kl_weight)",
        "step",
        "loss",
        &series,
        &refs,
    );
    std::fs::write(path, svg).with_context(|| format!("{}: cannot write", path.display()))
}

const WIDTH: f64 = 800.0;
const HEIGHT: f64 = 480.0;
/// The plot area's margins: left (tick labels and the axis name), right, top (title),
/// bottom (tick labels and the axis name).
const MARGIN: (f64, f64, f64, f64) = (80.0, 20.0, 44.0, 56.0);

/// A point a log chart can draw.
fn shown(p: &&(f64, f64)) -> bool {
    p.0.is_finite() && p.1.is_finite() && p.1 > 0.0
}

/// The plot area and its ranges: x from 0 to `x_max`, y (log) from `lo` to `hi`.
struct Area {
    x_max: f64,
    lo: f64,
    hi: f64,
    /// Left and top edges, width and height, in SVG units.
    l: f64,
    t: f64,
    pw: f64,
    ph: f64,
}

impl Area {
    /// Ranges that hold every shown point of `series` and the references' levels (y with
    /// 10% to spare).
    fn of(series: &[Series], refs: &[Reference]) -> Self {
        let levels: Vec<(f64, f64)> = refs.iter().map(|r| (0.0, r.y)).collect();
        let pts = || {
            series
                .iter()
                .flat_map(|s| s.points.iter())
                .chain(&levels)
                .filter(shown)
        };
        let x_max = pts().map(|p| p.0).fold(1.0f64, f64::max);
        let (lo, hi) = pts().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
        let (lo, hi) = if lo <= hi {
            (lo * 0.9, hi * 1.1)
        } else {
            (1e-3, 1.0)
        };
        let (l, r, t, b) = MARGIN;
        Area {
            x_max,
            lo,
            hi,
            l,
            t,
            pw: WIDTH - l - r,
            ph: HEIGHT - t - b,
        }
    }

    fn sx(&self, x: f64) -> f64 {
        self.l + x / self.x_max * self.pw
    }

    fn sy(&self, y: f64) -> f64 {
        let (lo, hi) = (self.lo.ln(), self.hi.ln());
        self.t + self.ph - (y.ln() - lo) / (hi - lo) * self.ph
    }
}

/// A chart of `series` with a linear x axis from 0 and a log y axis (points with y <= 0
/// or not finite are left out). Series without points get no legend entry. (The charts
/// drawn have a reference line: this form is the tests'.)
#[cfg(test)]
fn log_chart(title: &str, x_desc: &str, y_desc: &str, series: &[Series]) -> String {
    chart(title, x_desc, y_desc, series, &[])
}

/// [`log_chart`] with dashed horizontal reference lines (those a log axis cannot show
/// are left out, legend entry included).
fn chart(title: &str, x_desc: &str, y_desc: &str, series: &[Series], refs: &[Reference]) -> String {
    let area = Area::of(series, refs);
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<?xml version="1.0" encoding="UTF-8"?>
<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{HEIGHT}" viewBox="0 0 {WIDTH} {HEIGHT}" font-family="sans-serif" font-size="13">
<rect width="100%" height="100%" fill="white"/>
<text x="{}" y="26" font-size="20" text-anchor="middle">{}</text>
"#,
        WIDTH / 2.0,
        xml(title)
    );
    axes(&mut s, &area, x_desc, y_desc);
    for se in series {
        let line: Vec<String> = se
            .points
            .iter()
            .filter(shown)
            .map(|&(x, y)| format!("{:.1},{:.1}", area.sx(x), area.sy(y)))
            .collect();
        let _ = writeln!(
            s,
            r#"<polyline fill="none" stroke="{}" stroke-width="1.5" points="{}"/>"#,
            se.colour,
            line.join(" ")
        );
    }
    let refs: Vec<&Reference> = refs.iter().filter(|r| shown(&&(0.0, r.y))).collect();
    for r in &refs {
        let py = area.sy(r.y);
        let _ = writeln!(
            s,
            r#"<line x1="{:.1}" y1="{py:.1}" x2="{:.1}" y2="{py:.1}" stroke="{}" stroke-width="1.5" stroke-dasharray="6 4"/>"#,
            area.l,
            area.l + area.pw,
            r.colour
        );
    }
    legend(&mut s, &area, series, &refs);
    s.push_str("</svg>\n");
    s
}

/// The grid with its tick labels, the frame and the axes' names.
fn axes(s: &mut String, a: &Area, x_desc: &str, y_desc: &str) {
    let (l, t, pw, ph) = (a.l, a.t, a.pw, a.ph);
    for x in linear_ticks(a.x_max) {
        let px = a.sx(x);
        let _ = writeln!(
            s,
            r##"<line x1="{px:.1}" y1="{t}" x2="{px:.1}" y2="{:.1}" stroke="#e0e0e0"/><text x="{px:.1}" y="{:.1}" text-anchor="middle">{}</text>"##,
            t + ph,
            t + ph + 18.0,
            tick_label(x)
        );
    }
    for y in log_ticks(a.lo, a.hi) {
        let py = a.sy(y);
        let _ = writeln!(
            s,
            r##"<line x1="{l}" y1="{py:.1}" x2="{:.1}" y2="{py:.1}" stroke="#e0e0e0"/><text x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"##,
            l + pw,
            l - 6.0,
            py + 4.0,
            tick_label(y)
        );
    }
    let _ = writeln!(
        s,
        r#"<rect x="{l}" y="{t}" width="{pw}" height="{ph}" fill="none" stroke="black"/>
<text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>
<text x="18" y="{:.1}" text-anchor="middle" transform="rotate(-90 18 {:.1})">{}</text>"#,
        l + pw / 2.0,
        HEIGHT - 14.0,
        xml(x_desc),
        t + ph / 2.0,
        t + ph / 2.0,
        xml(y_desc)
    );
}

/// The legend, top right inside the plot: one entry per series with points, then one
/// (dashed) per reference line. Wide enough for the longest label (about 7.5 units a
/// character at font size 13).
fn legend(s: &mut String, a: &Area, series: &[Series], refs: &[&Reference]) {
    let entries: Vec<(&str, &str, &str)> = series
        .iter()
        .filter(|se| se.points.iter().any(|p| shown(&p)))
        .map(|se| (se.label.as_str(), se.colour, ""))
        .chain(
            refs.iter()
                .map(|r| (r.label.as_str(), r.colour, r#" stroke-dasharray="6 4""#)),
        )
        .collect();
    let longest = entries
        .iter()
        .map(|e| e.0.chars().count())
        .max()
        .unwrap_or(0);
    let lw = (50.0 + 7.5 * longest as f64).max(150.0);
    let lx = a.l + a.pw - lw - 10.0;
    let _ = writeln!(
        s,
        r#"<rect x="{lx}" y="{}" width="{lw}" height="{}" fill="white" stroke="black"/>"#,
        a.t + 10.0,
        8.0 + 20.0 * entries.len() as f64
    );
    for (i, (label, colour, dash)) in entries.iter().enumerate() {
        let y = a.t + 28.0 + 20.0 * i as f64;
        let _ = writeln!(
            s,
            r#"<line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{}" stroke-width="1.5"{dash}/><text x="{:.1}" y="{:.1}">{}</text>"#,
            lx + 8.0,
            y - 4.0,
            lx + 32.0,
            y - 4.0,
            colour,
            lx + 40.0,
            y,
            xml(label)
        );
    }
}

/// Ticks at 0 and multiples of 1, 2 or 5 × 10^k, about five over `0..=max`.
fn linear_ticks(max: f64) -> Vec<f64> {
    let raw = max / 5.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    (0..)
        .map(|k| k as f64 * step)
        .take_while(|x| *x <= max * (1.0 + 1e-9))
        .collect()
}

/// Ticks at the powers of ten in `lo..=hi`, with 2× and 5× between them when the range
/// spans less than two decades (1 to 9× when less than one).
fn log_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let decades = hi.log10() - lo.log10();
    let mults: &[f64] = if decades >= 2.0 {
        &[1.0]
    } else if decades >= 0.7 {
        &[1.0, 2.0, 5.0]
    } else {
        &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]
    };
    let (k0, k1) = (lo.log10().floor() as i32, hi.log10().ceil() as i32);
    (k0..=k1)
        .flat_map(|k| mults.iter().map(move |m| m * 10f64.powi(k)))
        .filter(|v| *v >= lo && *v <= hi)
        .collect()
}

/// A tick value, short: `0.02`, `5`, `2000`, `1e-5`.
fn tick_label(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if (1e-3..1e5).contains(&v.abs()) {
        // 4 significant digits, so that 3 × 0.1 does not print as 0.30000000000000004.
        let digits = (3 - v.abs().log10().floor() as i32).max(0) as usize;
        let t = format!("{v:.digits$}");
        if t.contains('.') {
            t.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            t
        }
    } else {
        format!("{v:e}")
    }
}

/// `text` with XML's special characters escaped.
fn xml(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        assert_eq!(
            linear_ticks(1000.0),
            [0.0, 200.0, 400.0, 600.0, 800.0, 1000.0]
        );
        assert_eq!(linear_ticks(4.0), [0.0, 1.0, 2.0, 3.0, 4.0]);
        assert_eq!(log_ticks(0.009, 11.0), [0.01, 0.1, 1.0, 10.0]);
        assert_eq!(log_ticks(0.15, 1.1), [0.2, 0.5, 1.0]);
        assert_eq!(tick_label(0.0), "0");
        assert_eq!(tick_label(0.02), "0.02");
        assert_eq!(tick_label(2000.0), "2000");
        assert_eq!(tick_label(1e-5), "1e-5");
    }

    #[test]
    fn one_polyline_and_legend_entry_per_series() {
        let s = |label: &str, colour, points| Series {
            label: label.into(),
            colour,
            points,
        };
        let series = [
            s("train", "blue", vec![(0.0, 1.0), (10.0, 0.5)]),
            s("val <z=0>", "red", vec![(10.0, 0.7)]),
            s("empty", "green", vec![]),
        ];
        let svg = log_chart("t", "step", "loss", &series);
        assert_eq!(svg.matches("<polyline").count(), 3);
        assert!(svg.contains("val &lt;z=0&gt;"));
        assert!(!svg.contains(">empty<"));
        assert!(svg.trim_end().ends_with("</svg>"));
    }

    #[test]
    fn the_loss_curve_has_three_series_and_the_baseline_line() {
        let p = |step, v: Option<f64>| LossPoint {
            step,
            train_loss: 1.0 / step as f64,
            train_l1: 0.5,
            val_loss: v,
            val_l1_z0: v.map(|v| v / 2.0),
            baseline_l1: v.map(|_| 0.03),
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("loss.svg");
        loss_curve(&path, &[p(10, Some(0.8)), p(20, Some(0.4))]).unwrap();
        let svg = std::fs::read_to_string(&path).unwrap();
        assert_eq!(svg.matches("<polyline").count(), 3);
        assert_eq!(svg.matches(r#"stroke-dasharray="6 4""#).count(), 2);
        for label in ["train", "validation L1, z = 0", "copy current joints"] {
            assert!(svg.contains(label), "{label} missing");
        }
        // The baseline is inside the plot: the y range reaches down to it.
        let a = Area::of(
            &[],
            &[Reference {
                label: String::new(),
                colour: "gray",
                y: 0.03,
            }],
        );
        assert!(a.lo <= 0.03 && a.hi >= 0.03);
        // A history from before z = 0 and the baseline existed: two series, no line.
        let old = LossPoint {
            val_l1_z0: None,
            baseline_l1: None,
            ..p(10, Some(0.8))
        };
        loss_curve(&path, &[old]).unwrap();
        let svg = std::fs::read_to_string(&path).unwrap();
        assert!(!svg.contains("stroke-dasharray"));
        assert!(!svg.contains("z = 0"));
    }
}
