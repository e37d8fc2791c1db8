//! `report`: rollouts to the paper's Tables I/II and Figures 3/4.
//!
//! Force is the L2 norm of (fx, fy, fz) of every raw F/T sample of a rollout (no
//! smoothing), as in the paper. A table row pools the samples of its rollouts: mean,
//! standard deviation (unbiased, ddof = 1) and maximum; the success rate is successes /
//! rollouts. The Welch t-test compares the pooled samples of the first two policies (all
//! rollouts): t = (m1 - m2) / sqrt(s1²/n1 + s2²/n2), Welch–Satterthwaite degrees of
//! freedom, two-sided p from the Student t distribution. One table and one figure set per
//! tissue (`forceact.session` metadata key `tissue`), in sorted order: Table I, II, ...

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use rayon::prelude::*;
use schemas::recording::{self as rec, Label};
use serde::Serialize;
use statrs::distribution::{ContinuousCDF, StudentsT};

/// `host report` arguments.
#[derive(clap::Args, Debug, Clone)]
pub struct ReportArgs {
    /// A policy's rollouts as NAME=PATH (files or folders; repeat NAME=PATH to add more
    /// paths). The first two policies are compared by the t-test.
    #[arg(long = "policy", required = true)]
    pub policies: Vec<String>,
    /// Output folder.
    #[arg(short, long)]
    pub out: PathBuf,
    /// Histogram bin width, newtons.
    #[arg(long, default_value_t = 0.25)]
    pub bin_width: f64,
    /// Ignore the tissue metadata: one table for everything.
    #[arg(long)]
    pub no_tissue_split: bool,
    /// Published numbers to print beside each table: `paper` (the paper's Tables I and
    /// II and its human demonstrator, built in) or a TOML file of the same shape
    /// (host/reference/paper.toml).
    #[arg(long)]
    pub reference: Option<String>,
}

/// Published results to compare a run with (host/reference/paper.toml).
#[derive(Clone, Debug, serde::Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Reference {
    pub source: String,
    #[serde(default)]
    pub table: Vec<RefTable>,
    #[serde(default)]
    pub baseline: Vec<RefBaseline>,
}

/// One published table, matched to a run's table by tissue.
#[derive(Clone, Debug, serde::Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RefTable {
    pub tissue: String,
    pub title: String,
    #[serde(default)]
    pub welch: Option<String>,
    pub rows: Vec<RefRow>,
}

#[derive(Clone, Debug, serde::Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RefRow {
    pub policy: String,
    /// `all` or `successful` rollouts.
    pub set: String,
    pub mean: f64,
    pub std: f64,
    pub max: f64,
    #[serde(default)]
    pub success_rate: Option<f64>,
}

/// A published baseline without a table of its own (the human demonstrator).
#[derive(Clone, Debug, serde::Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RefBaseline {
    pub name: String,
    pub mean: f64,
    pub std: f64,
    pub success_rate: f64,
}

/// The paper's numbers, built in.
pub const PAPER_REFERENCE: &str = include_str!("../reference/paper.toml");

impl Reference {
    /// `paper` or a path to a TOML file.
    pub fn load(what: &str) -> Result<Reference> {
        let (text, name) = if what == "paper" {
            (
                PAPER_REFERENCE.to_owned(),
                "the built-in paper reference".to_owned(),
            )
        } else {
            (
                std::fs::read_to_string(what)
                    .with_context(|| format!("--reference {what}: cannot read"))?,
                what.to_owned(),
            )
        };
        toml::from_str(&text).with_context(|| format!("{name}: not a valid reference file"))
    }

    /// The Markdown printed under a run's table of `tissue`.
    pub fn markdown(&self, tissue: &str) -> String {
        let mut s = String::new();
        for t in self.table.iter().filter(|t| t.tissue == tissue) {
            s += &format!(
                "\n#### {}\n\n| Policy | Mean Force (N) | Std. Dev. of Force (N) | Max Force (N) | Success Rate |\n|---|---|---|---|---|\n",
                t.title
            );
            for r in &t.rows {
                let set = if r.set == "successful" {
                    "Successful Rollouts"
                } else {
                    "All Rollouts"
                };
                s += &format!(
                    "| {} ({set}) | {:.2} | {:.2} | {:.2} | {} |\n",
                    r.policy,
                    r.mean,
                    r.std,
                    r.max,
                    r.success_rate
                        .map(|v| format!("{:.0}%", v * 100.0))
                        .unwrap_or_default()
                );
            }
            if let Some(w) = &t.welch {
                s += &format!("\nWelch t-test in the paper: {w}\n");
            }
        }
        if !s.is_empty() {
            for b in &self.baseline {
                s += &format!(
                    "\n{}: {:.0}% success, {:.2} ± {:.2} N.\n",
                    b.name,
                    b.success_rate * 100.0,
                    b.mean,
                    b.std
                );
            }
            s += &format!("\nSource: {}.\n", self.source);
        }
        s
    }
}

/// Pooled statistics of a set of force samples.
#[derive(Clone, Copy, Debug, Default, Serialize, PartialEq)]
pub struct Pooled {
    pub n: u64,
    pub mean: f64,
    pub std: f64,
    pub max: f64,
}

impl Pooled {
    pub fn of(x: &[f64]) -> Pooled {
        let n = x.len();
        if n == 0 {
            return Pooled::default();
        }
        let mean = x.iter().sum::<f64>() / n as f64;
        let var = if n > 1 {
            x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (n - 1) as f64
        } else {
            0.0
        };
        Pooled {
            n: n as u64,
            mean,
            std: var.sqrt(),
            max: x.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        }
    }
}

/// Welch's unequal-variance t-test.
#[derive(Clone, Copy, Debug, Serialize, PartialEq)]
pub struct Welch {
    pub t: f64,
    pub df: f64,
    pub p: f64,
}

pub fn welch(a: &Pooled, b: &Pooled) -> Result<Welch> {
    if a.n < 2 || b.n < 2 {
        bail!("the t-test needs at least 2 samples per group");
    }
    let va = a.std * a.std / a.n as f64;
    let vb = b.std * b.std / b.n as f64;
    let se = (va + vb).sqrt();
    if se == 0.0 {
        bail!("the t-test is undefined: both groups have zero variance");
    }
    let t = (a.mean - b.mean) / se;
    let df = (va + vb).powi(2) / (va * va / (a.n as f64 - 1.0) + vb * vb / (b.n as f64 - 1.0));
    let dist = StudentsT::new(0.0, 1.0, df).map_err(|e| anyhow!("{e}"))?;
    let p = 2.0 * dist.cdf(-t.abs());
    Ok(Welch { t, df, p })
}

/// One rollout's forces.
#[derive(Clone, Debug)]
pub struct Rollout {
    pub path: PathBuf,
    pub success: bool,
    pub tissue: String,
    pub forces: Vec<f64>,
    /// The simulated rig's judge, when the recording carries it.
    pub outcome: Option<schemas::sim_api::Outcome>,
}

/// Loads a rollout recording (unfinished files are read as far as they go).
pub fn load_rollout(path: &Path) -> Result<Rollout> {
    let (scan, st) = crate::read::load_with(path, true, crate::read::Images::Skip)?;
    if st.wrench_raw.is_empty() {
        bail!("{}: no /ati/wrench messages", path.display());
    }
    let label = crate::read::label_of(&scan, Some(&st));
    Ok(Rollout {
        path: path.to_owned(),
        success: label == Label::Success,
        tissue: scan
            .meta(rec::META_SESSION, rec::KEY_TISSUE)
            .unwrap_or("")
            .to_owned(),
        forces: st
            .wrench_raw
            .iter()
            .map(|w| (w.wrench[0].powi(2) + w.wrench[1].powi(2) + w.wrench[2].powi(2)).sqrt())
            .collect(),
        outcome: scan
            .meta(rec::META_EPISODE, rec::KEY_OUTCOME)
            .and_then(|j| serde_json::from_str(j).ok()),
    })
}

/// One policy's row pair.
#[derive(Clone, Debug, Serialize)]
pub struct PolicyRow {
    pub policy: String,
    pub rollouts: usize,
    pub successes: usize,
    pub success_rate: f64,
    pub all: Pooled,
    pub successful: Pooled,
}

/// One table (one tissue).
#[derive(Clone, Debug, Serialize)]
pub struct Table {
    pub tissue: String,
    pub rows: Vec<PolicyRow>,
    pub welch: Option<Welch>,
}

impl Table {
    pub fn markdown(&self, title: &str) -> String {
        let mut s = format!("### {title}\n\n| Policy | Mean Force (N) | Std. Dev. of Force (N) | Max Force (N) | Success Rate |\n|---|---|---|---|---|\n");
        for r in &self.rows {
            s += &format!(
                "| {} (All Rollouts) | {:.2} | {:.2} | {:.2} | {:.0}% ({}/{}) |\n",
                r.policy,
                r.all.mean,
                r.all.std,
                r.all.max,
                r.success_rate * 100.0,
                r.successes,
                r.rollouts
            );
            s += &format!(
                "| {} (Successful Rollouts) | {} | {} | {} | |\n",
                r.policy,
                fmt_opt(r.successful.n, r.successful.mean),
                fmt_opt(r.successful.n, r.successful.std),
                fmt_opt(r.successful.n, r.successful.max)
            );
        }
        if let Some(w) = &self.welch {
            s += &format!(
                "\nWelch t-test, {} vs {} (all rollouts): t = {:.3}, df = {:.1}, p = {:.3e}\n",
                self.rows[0].policy, self.rows[1].policy, w.t, w.df, w.p
            );
        }
        s
    }

    pub fn csv(&self) -> String {
        let mut s = String::from(
            "policy,rollouts,set,samples,mean_force_n,std_force_n,max_force_n,success_rate\n",
        );
        for r in &self.rows {
            for (set, p) in [("all", r.all), ("successful", r.successful)] {
                s += &format!(
                    "{},{},{set},{},{},{},{},{}\n",
                    csv_field(&r.policy),
                    r.rollouts,
                    p.n,
                    p.mean,
                    p.std,
                    p.max,
                    r.success_rate
                );
            }
        }
        if let Some(w) = &self.welch {
            s += &format!("# welch_t={},df={},p={}\n", w.t, w.df, w.p);
        }
        s
    }
}

fn fmt_opt(n: u64, v: f64) -> String {
    if n == 0 {
        "-".into()
    } else {
        format!("{v:.2}")
    }
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_owned()
    }
}

/// Builds the tables from rollouts grouped by policy (in the given order).
pub fn tables(policies: &[(String, Vec<Rollout>)], split_tissue: bool) -> Result<Vec<Table>> {
    let mut tissues: Vec<String> = policies
        .iter()
        .flat_map(|(_, rs)| {
            rs.iter().map(|r| {
                if split_tissue {
                    r.tissue.clone()
                } else {
                    String::new()
                }
            })
        })
        .collect();
    tissues.sort();
    tissues.dedup();
    let mut out = Vec::new();
    for tissue in tissues {
        let mut rows = Vec::new();
        for (name, rs) in policies {
            let sel: Vec<&Rollout> = rs
                .iter()
                .filter(|r| !split_tissue || r.tissue == tissue)
                .collect();
            if sel.is_empty() {
                continue;
            }
            let all: Vec<f64> = sel.iter().flat_map(|r| r.forces.iter().copied()).collect();
            let ok: Vec<f64> = sel
                .iter()
                .filter(|r| r.success)
                .flat_map(|r| r.forces.iter().copied())
                .collect();
            let successes = sel.iter().filter(|r| r.success).count();
            rows.push(PolicyRow {
                policy: name.clone(),
                rollouts: sel.len(),
                successes,
                success_rate: successes as f64 / sel.len() as f64,
                all: Pooled::of(&all),
                successful: Pooled::of(&ok),
            });
        }
        let welch = if rows.len() >= 2 {
            welch(&rows[0].all, &rows[1].all).ok()
        } else {
            None
        };
        out.push(Table {
            tissue,
            rows,
            welch,
        });
    }
    Ok(out)
}

/// Normalised histogram (fractions summing to 1) with bins of `width` from 0.
pub fn histogram(x: &[f64], width: f64, bins: usize) -> Vec<f64> {
    let mut h = vec![0.0; bins];
    if x.is_empty() {
        return h;
    }
    for v in x {
        let b = ((v / width).floor().max(0.0) as usize).min(bins - 1);
        h[b] += 1.0;
    }
    for v in &mut h {
        *v /= x.len() as f64;
    }
    h
}

/// Registers a TrueType font for plotters' text once per process (DejaVu or Liberation
/// from the usual places, or `FORCEACT_FONT`). Every figure of `host report` needs it:
/// with plotters' `ab_glyph` feature, text fails without a registered font.
pub fn font_once() -> Result<()> {
    use std::sync::OnceLock;
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let mut cands: Vec<PathBuf> = std::env::var_os("FORCEACT_FONT")
            .map(PathBuf::from)
            .into_iter()
            .collect();
        for p in [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/truetype/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
        ] {
            cands.push(p.into());
        }
        for c in cands {
            if let Ok(b) = std::fs::read(&c) {
                let b: &'static [u8] = Box::leak(b.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, b).is_ok() {
                    return Ok(());
                }
            }
        }
        Err("no TrueType font found for the figures' text; set FORCEACT_FONT to a .ttf file".into())
    })
    .clone()
    .map_err(|e| anyhow!(e))
}

type Area<DB> = DrawingArea<DB, Shift>;

fn e<E: std::fmt::Debug>(x: E) -> anyhow::Error {
    anyhow!("plotting: {x:?}")
}

const COLOURS: [RGBColor; 4] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
];

fn draw_bar<DB: DrawingBackend>(root: Area<DB>, t: &Table, title: &str) -> Result<()> {
    root.fill(&WHITE).map_err(e)?;
    let ymax = t
        .rows
        .iter()
        .map(|r| r.all.mean + r.all.std)
        .fold(0.0, f64::max)
        * 1.15
        + 1e-9;
    let n = t.rows.len();
    let names: Vec<String> = t.rows.iter().map(|r| r.policy.clone()).collect();
    let mut c = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(56)
        .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), 0f64..ymax)
        .map_err(e)?;
    c.configure_mesh()
        .disable_x_mesh()
        .x_labels(n)
        .x_label_formatter(&|x| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < names.len() {
                names[i as usize].clone()
            } else {
                String::new()
            }
        })
        .y_desc("Mean total force (N)")
        .draw()
        .map_err(e)?;
    for (i, r) in t.rows.iter().enumerate() {
        let x = i as f64;
        let col = COLOURS[i % COLOURS.len()];
        c.draw_series(std::iter::once(Rectangle::new(
            [(x - 0.3, 0.0), (x + 0.3, r.all.mean)],
            col.filled(),
        )))
        .map_err(e)?;
        let (lo, hi) = ((r.all.mean - r.all.std).max(0.0), r.all.mean + r.all.std);
        c.draw_series(std::iter::once(PathElement::new(
            vec![(x, lo), (x, hi)],
            BLACK.stroke_width(2),
        )))
        .map_err(e)?;
        for y in [lo, hi] {
            c.draw_series(std::iter::once(PathElement::new(
                vec![(x - 0.08, y), (x + 0.08, y)],
                BLACK.stroke_width(2),
            )))
            .map_err(e)?;
        }
    }
    root.present().map_err(e)?;
    Ok(())
}

fn draw_hist<DB: DrawingBackend>(
    root: Area<DB>,
    hists: &[(String, Vec<f64>)],
    width: f64,
    title: &str,
) -> Result<()> {
    root.fill(&WHITE).map_err(e)?;
    let bins = hists.first().map_or(1, |h| h.1.len());
    let ymax = hists
        .iter()
        .flat_map(|h| h.1.iter().copied())
        .fold(0.0, f64::max)
        * 1.1
        + 1e-9;
    let mut c = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(56)
        .build_cartesian_2d(0f64..(bins as f64 * width), 0f64..ymax)
        .map_err(e)?;
    c.configure_mesh()
        .x_desc("Total force (N)")
        .y_desc("Fraction of time")
        .draw()
        .map_err(e)?;
    let k = hists.len().max(1) as f64;
    for (i, (name, h)) in hists.iter().enumerate() {
        let col = COLOURS[i % COLOURS.len()];
        c.draw_series(h.iter().enumerate().map(|(b, v)| {
            let x0 = b as f64 * width + i as f64 * width / k;
            Rectangle::new([(x0, 0.0), (x0 + width / k, *v)], col.filled())
        }))
        .map_err(e)?
        .label(name.clone())
        .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 10, y + 5)], col.filled()));
    }
    c.configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
}

fn draw_diff<DB: DrawingBackend>(
    root: Area<DB>,
    diff: &[f64],
    width: f64,
    title: &str,
    ydesc: &str,
) -> Result<()> {
    root.fill(&WHITE).map_err(e)?;
    let m = diff.iter().map(|v| v.abs()).fold(0.0, f64::max) * 1.1 + 1e-9;
    let mut c = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(64)
        .build_cartesian_2d(0f64..(diff.len() as f64 * width), -m..m)
        .map_err(e)?;
    c.configure_mesh()
        .x_desc("Total force (N)")
        .y_desc(ydesc)
        .draw()
        .map_err(e)?;
    c.draw_series(diff.iter().enumerate().map(|(b, v)| {
        let x0 = b as f64 * width;
        let col = if *v >= 0.0 { COLOURS[0] } else { COLOURS[1] };
        Rectangle::new([(x0, 0.0), (x0 + width, *v)], col.filled())
    }))
    .map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
}

/// Writes a figure as PNG and SVG.
fn figure(
    out: &Path,
    stem: &str,
    draw_png: impl Fn(Area<BitMapBackend>) -> Result<()>,
    draw_svg: impl Fn(Area<SVGBackend>) -> Result<()>,
) -> Result<()> {
    let (w, h) = (720u32, 480u32);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    draw_png(BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area())?;
    let img = image::RgbImage::from_raw(w, h, buf).context("figure buffer")?;
    img.save(out.join(format!("{stem}.png")))?;
    let svg_path = out.join(format!("{stem}.svg"));
    draw_svg(SVGBackend::new(&svg_path, (w, h)).into_drawing_area())?;
    Ok(())
}

/// The whole report.
pub fn run(args: &ReportArgs) -> Result<()> {
    let mut groups: Vec<(String, Vec<PathBuf>)> = Vec::new();
    for p in &args.policies {
        let (name, path) = p
            .split_once('=')
            .with_context(|| format!("--policy {p:?}: use NAME=PATH"))?;
        match groups.iter_mut().find(|g| g.0 == name) {
            Some(g) => g.1.push(path.into()),
            None => groups.push((name.to_owned(), vec![path.into()])),
        }
    }
    let mut policies = Vec::new();
    for (name, paths) in groups {
        let found = crate::read::discover(&paths)?;
        let rs: Vec<Result<Rollout>> = found.par_iter().map(|f| load_rollout(&f.path)).collect();
        let mut ok = Vec::new();
        for r in rs {
            match r {
                Ok(r) => ok.push(r),
                Err(e) => eprintln!("host report: skipped: {e:#}"),
            }
        }
        if ok.is_empty() {
            bail!("policy {name:?}: no readable rollouts");
        }
        policies.push((name, ok));
    }
    let tables = tables(&policies, !args.no_tissue_split)?;
    let reference = args.reference.as_deref().map(Reference::load).transpose()?;
    write_outputs(
        &args.out,
        &policies,
        &tables,
        args.bin_width,
        !args.no_tissue_split,
        reference.as_ref(),
    )
}

fn roman(i: usize) -> &'static str {
    ["I", "II", "III", "IV", "V", "VI", "VII", "VIII"]
        .get(i)
        .copied()
        .unwrap_or("N")
}

/// Writes tables (Markdown, CSV, JSON) and figures (PNG, SVG).
pub fn write_outputs(
    out: &Path,
    policies: &[(String, Vec<Rollout>)],
    tables: &[Table],
    bin_width: f64,
    split_tissue: bool,
    reference: Option<&Reference>,
) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    let fonts = font_once();
    if let Err(err) = &fonts {
        eprintln!("host report: figures skipped: {err}");
    }
    let mut md = String::new();
    for (i, t) in tables.iter().enumerate() {
        let tissue = if t.tissue.is_empty() {
            "all".to_string()
        } else {
            t.tissue.clone()
        };
        let stem = format!("table{}_{}", i + 1, tissue);
        let title = format!("Table {}: rollouts on the {} tissue", roman(i), tissue);
        let mut table_md = t.markdown(&title);
        if let Some(r) = reference {
            table_md += &r.markdown(&t.tissue);
        }
        md += &table_md;
        md.push('\n');
        std::fs::write(out.join(format!("{stem}.md")), &table_md)?;
        std::fs::write(out.join(format!("{stem}.csv")), t.csv())?;
        if fonts.is_err() {
            continue;
        }
        table_figures(out, policies, t, 3 + i, &tissue, bin_width, split_tissue)?;
    }
    let judged: Vec<(String, Vec<crate::phases::Judged>)> = policies
        .iter()
        .map(|(n, rs)| {
            let j = rs
                .iter()
                .map(|r| crate::phases::Judged {
                    tissue: &r.tissue,
                    success: r.success,
                    outcome: r.outcome.as_ref(),
                })
                .collect();
            (n.clone(), j)
        })
        .collect();
    let phases = crate::phases::rows(&judged, split_tissue);
    let phases_md = crate::phases::markdown(&phases);
    std::fs::write(out.join("phases.md"), &phases_md)?;
    std::fs::write(out.join("phases.csv"), crate::phases::csv(&phases))?;
    md += &phases_md;
    let misses = crate::phases::misses(&judged, split_tissue);
    let misses_md = crate::phases::misses_markdown(&misses);
    std::fs::write(out.join("misses.md"), &misses_md)?;
    md.push('\n');
    md += &misses_md;
    std::fs::write(out.join("tables.md"), md)?;
    let mut by_policy = BTreeMap::new();
    for (n, rs) in policies {
        by_policy.insert(
            n.clone(),
            rs.iter().map(|r| r.path.clone()).collect::<Vec<_>>(),
        );
    }
    std::fs::write(
        out.join("report.json"),
        serde_json::to_vec_pretty(
            &serde_json::json!({"tables": tables, "phases": phases, "misses": misses, "rollouts": by_policy, "reference": reference}),
        )?,
    )?;
    Ok(())
}

/// Figure `fig` (a: bars, b: histograms, c: the first two policies' difference) of
/// table `t`: the forces of every rollout of its tissue (of all when not `split_tissue`).
fn table_figures(
    out: &Path,
    policies: &[(String, Vec<Rollout>)],
    t: &Table,
    fig: usize,
    tissue: &str,
    bin_width: f64,
    split_tissue: bool,
) -> Result<()> {
    // Histograms over all rollouts of the tissue.
    let sel = |rs: &[Rollout]| -> Vec<f64> {
        rs.iter()
            .filter(|r| !split_tissue || r.tissue == t.tissue)
            .flat_map(|r| r.forces.iter().copied())
            .collect()
    };
    // A policy with no rollout on this tissue (the expert on the unseen one) has no bars
    // and no place in the legend.
    let all: Vec<(String, Vec<f64>)> = policies
        .iter()
        .map(|(n, rs)| (n.clone(), sel(rs)))
        .filter(|(_, x)| !x.is_empty())
        .collect();
    let fmax = all
        .iter()
        .flat_map(|a| a.1.iter().copied())
        .fold(0.0, f64::max);
    let bins = ((fmax / bin_width).floor() as usize + 1).clamp(1, 400);
    let hists: Vec<(String, Vec<f64>)> = all
        .iter()
        .map(|(n, x)| (n.clone(), histogram(x, bin_width, bins)))
        .collect();
    figure(
        out,
        &format!("figure{fig}a_{tissue}_bar"),
        |a| {
            draw_bar(
                a,
                t,
                &format!("Fig. {fig}(a): mean force ± std, {tissue} tissue"),
            )
        },
        |a| {
            draw_bar(
                a,
                t,
                &format!("Fig. {fig}(a): mean force ± std, {tissue} tissue"),
            )
        },
    )?;
    let ht = format!("Fig. {fig}(b): normalised force histogram, {tissue} tissue");
    figure(
        out,
        &format!("figure{fig}b_{tissue}_histogram"),
        |a| draw_hist(a, &hists, bin_width, &ht),
        |a| draw_hist(a, &hists, bin_width, &ht),
    )?;
    if hists.len() >= 2 {
        let diff: Vec<f64> = hists[0]
            .1
            .iter()
            .zip(&hists[1].1)
            .map(|(a, b)| a - b)
            .collect();
        let dt = format!("Fig. {fig}(c): histogram difference, {tissue} tissue");
        let yd = format!("{} − {}", hists[0].0, hists[1].0);
        figure(
            out,
            &format!("figure{fig}c_{tissue}_difference"),
            |a| draw_diff(a, &diff, bin_width, &dt, &yd),
            |a| draw_diff(a, &diff, bin_width, &dt, &yd),
        )?;
    }
    Ok(())
}
