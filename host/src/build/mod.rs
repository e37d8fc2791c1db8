//! `build`: recordings to training sets (ACT HDF5, LeRobot v3.0 and v2.1), through the shared
//! preprocessing in `schemas::preprocess`.
//!
//! Output (under `--out`):
//! * `act/episode_N.hdf5` (N = the episode's index in the filtered, sorted input list, so
//!   shards never collide) and `act/dataset_stats.json` (this shard's statistics);
//! * `lerobot/` a LeRobot v3.0 (or, with `--format lerobot-v2.1`, v2.1) dataset
//!   (episode indices 0.. within this output);
//! * `build_report.json`: every input, converted or why not.
//!
//! Everything written depends only on the inputs and the options (sorted inputs, results
//! gathered in input order, statistics combined sequentially, no times or host names), so
//! the same input gives byte-identical output whatever the thread count.
//!
//! This module selects the inputs and runs the passes; the parts, each importing only
//! the ones above it in this list: `opts` (what to do), `stats` (normalisation
//! statistics), `decode` (frames to pixels), `episode` (one episode read, aligned and
//! its rows), `act_hdf5` (the ACT writer), `lerobot_features` (what the LeRobot writers
//! share), `video` (MP4 through FFmpeg), `lerobot_v21` and `lerobot_v3` (the LeRobot
//! writers), `parquet_read` (LeRobot parquet files read back), `merge` (`host merge`:
//! v3.0 shards into one dataset through the v3.0 writer), `video_decode` (MP4 back to
//! pixels), `from_lerobot` (`host convert`: a v3.0 dataset into ACT HDF5 through the
//! ACT writer).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use rayon::prelude::*;
use schemas::preprocess::AlignStats;
use schemas::read::{self, Found};
use schemas::recording::Label;
use serde::Serialize;

mod act_hdf5;
mod decode;
mod episode;
mod from_lerobot;
mod lerobot_features;
pub mod lerobot_v21;
pub mod lerobot_v3;
mod merge;
mod opts;
mod parquet_read;
mod stats;
pub mod video;
pub mod video_decode;

pub use episode::EpisodeView;
use episode::{prepare, Episode};
pub use from_lerobot::{lerobot_to_act, ConvertOpts, ConvertSummary, SchemaMismatch};
pub use merge::{merge, MergeSummary};
pub use opts::{BuildOpts, Format, Vcodec, VideoOpts};
pub use stats::Feat;

/// One input's outcome.
#[derive(Clone, Debug, Serialize)]
pub struct Outcome {
    pub source: PathBuf,
    pub episode_index: Option<usize>,
    pub frames: usize,
    pub align: Option<AlignStats>,
    /// The device latencies its stamps were aligned with, ns per source (the recorded
    /// ones, or `--latency`'s).
    pub latency_ns: Option<schemas::latency::Latencies>,
    pub error: Option<String>,
}

/// What a build did.
#[derive(Clone, Debug, Serialize)]
pub struct BuildSummary {
    pub converted: usize,
    pub failed: usize,
    pub skipped_by_filter: usize,
    pub frames: usize,
    pub outcomes: Vec<Outcome>,
}

/// Runs a build.
pub fn build(opts: &BuildOpts) -> Result<BuildSummary> {
    let (selected, skipped) = select(opts)?;
    let act_dir = opts.out.join("act");
    let lr_dir = opts.out.join("lerobot");
    let want_act = matches!(opts.format, Format::Act | Format::Both);
    let want_lr = matches!(
        opts.format,
        Format::Lerobot | Format::LerobotV21 | Format::Both
    );
    if want_act {
        std::fs::create_dir_all(&act_dir)
            .with_context(|| format!("{}: cannot create", act_dir.display()))?;
    }
    if want_lr {
        std::fs::create_dir_all(lr_dir.join("meta"))?;
    }

    // Convert (parallel); LeRobot episode indices are assigned afterwards, so the
    // parquet files are written in a second parallel pass over the converted episodes.
    let converted = convert_all(selected, opts, want_act.then_some(&act_dir));
    let (outcomes, ok) = outcomes(&converted);

    if want_act {
        act_hdf5::write_act_stats(&act_dir, &ok, opts.preprocess.arms)?;
    }
    match opts.format {
        Format::LerobotV21 => lerobot_v21::write(&lr_dir, &ok, opts)?,
        Format::Lerobot | Format::Both => lerobot_v3::write(&lr_dir, &ok, opts)?,
        Format::Act => {}
    }
    let summary = BuildSummary {
        converted: ok.len(),
        failed: outcomes.iter().filter(|o| o.error.is_some()).count(),
        skipped_by_filter: skipped,
        frames: ok.iter().map(|e| e.2.frames).sum(),
        outcomes,
    };
    std::fs::create_dir_all(&opts.out)?;
    std::fs::write(
        opts.out.join("build_report.json"),
        serde_json::to_vec_pretty(&summary)?,
    )?;
    Ok(summary)
}

/// The inputs the filters and the shard keep, with their episode indices (in the
/// filtered, sorted list), and how many the filters dropped.
fn select(opts: &BuildOpts) -> Result<(Vec<(usize, Found)>, usize)> {
    let found = read::discover(&opts.inputs)?;
    let mut told = std::collections::BTreeSet::new();
    for f in &found {
        if let Some(e) = f.index_error.as_ref().filter(|e| told.insert((*e).clone())) {
            eprintln!("host build: warning: {e}; its episodes' labels are taken from the files");
        }
    }
    // Filters (labels may need the file's metadata).
    let keep: Vec<Option<Found>> = found
        .par_iter()
        .map(|f| {
            if !opts.sessions.is_empty() && !opts.sessions.contains(&f.session) {
                return None;
            }
            if opts.success_only || !opts.labels.is_empty() {
                let l = f.index_label.unwrap_or_else(|| quick_label(&f.path));
                if opts.success_only && l != Label::Success {
                    return None;
                }
                if !opts.labels.is_empty() && !opts.labels.contains(&l) {
                    return None;
                }
            }
            Some(f.clone())
        })
        .collect();
    let skipped = keep.iter().filter(|k| k.is_none()).count();
    let selected = keep
        .into_iter()
        .flatten()
        .enumerate()
        .filter(|(i, _)| opts.shard.is_none_or(|(k, n)| i % n == k))
        .collect();
    Ok((selected, skipped))
}

fn progress_bar(opts: &BuildOpts, len: usize) -> indicatif::ProgressBar {
    if !opts.progress {
        return indicatif::ProgressBar::hidden();
    }
    let b = indicatif::ProgressBar::new(len as u64);
    b.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} episodes ({per_sec}, eta {eta}) {msg}",
        )
        .expect("valid template"),
    );
    b
}

/// The conversion pass: every selected input converted in parallel (its ACT file written
/// under `act_dir` if given), results in input order.
fn convert_all(
    selected: Vec<(usize, Found)>,
    opts: &BuildOpts,
    act_dir: Option<&PathBuf>,
) -> Vec<(usize, Found, Result<Episode>)> {
    let bar = progress_bar(opts, selected.len());
    let converted = selected
        .into_par_iter()
        .map(|(idx, f)| {
            let act = act_dir.map(|d| d.join(format!("episode_{idx}.hdf5")));
            let r = convert(&f.path, opts, act.as_deref());
            bar.inc(1);
            if let Err(e) = &r {
                bar.println(format!("error: {e:#}"));
            }
            (idx, f, r)
        })
        .collect();
    bar.finish_and_clear();
    converted
}

/// Each input's outcome, and the episodes that converted.
fn outcomes(
    converted: &[(usize, Found, Result<Episode>)],
) -> (Vec<Outcome>, Vec<(usize, &Found, &Episode)>) {
    let mut outcomes = Vec::new();
    let mut ok: Vec<(usize, &Found, &Episode)> = Vec::new();
    for (idx, f, r) in converted {
        match r {
            Ok(ep) => {
                outcomes.push(Outcome {
                    source: f.path.clone(),
                    episode_index: Some(*idx),
                    frames: ep.frames,
                    align: Some(ep.align),
                    latency_ns: Some(ep.meta.latency),
                    error: None,
                });
                ok.push((*idx, f, ep));
            }
            Err(e) => outcomes.push(Outcome {
                source: f.path.clone(),
                episode_index: None,
                frames: 0,
                align: None,
                latency_ns: None,
                error: Some(format!("{e:#}")),
            }),
        }
    }
    (outcomes, ok)
}

/// The label of a file from its summary's metadata (cheap: the footer, the summary and
/// one metadata record are read), else from a pass over the file without its frames.
fn quick_label(path: &Path) -> Label {
    if let Some(l) = summary_label(path) {
        return l;
    }
    let mut st = read::Streams {
        images: read::Images::Skip,
        ..read::Streams::default()
    };
    match read::scan_file(path, Some(&mut st)) {
        Ok(s) => read::label_of(&s, Some(&st)),
        Err(_) => Label::Unlabelled,
    }
}

/// The `label` of the file's `forceact.episode` metadata, found through its summary.
fn summary_label(path: &Path) -> Option<Label> {
    use mcap::sans_io::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};
    use std::io::{Read, Seek, SeekFrom};
    let mut f = std::fs::File::open(path).ok()?;
    let size = f.metadata().ok()?.len();
    // No record is believed longer than the file (a lying length is not allocated).
    let limit = usize::try_from(size).ok()?;
    let opts = SummaryReaderOptions::default()
        .with_file_size(size)
        .with_record_length_limit(limit);
    let mut r = SummaryReader::new_with_options(opts);
    while let Some(ev) = r.next_event() {
        match ev.ok()? {
            SummaryReadEvent::ReadRequest(n) => {
                let buf = r.insert(n);
                let k = f.read(buf).ok()?;
                r.notify_read(k);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let at = f.seek(to).ok()?;
                r.notify_seeked(at);
            }
        }
    }
    let summary = r.finish()?;
    let index = summary
        .metadata_indexes
        .iter()
        .find(|mi| mi.name == schemas::recording::META_EPISODE)?;
    if index.offset.checked_add(index.length)? > size || index.length < 9 {
        return None;
    }
    let mut record = vec![0u8; usize::try_from(index.length).ok()?];
    f.seek(SeekFrom::Start(index.offset)).ok()?;
    f.read_exact(&mut record).ok()?;
    match mcap::parse_record(record[0], &record[9..]).ok()? {
        mcap::records::Record::Metadata(m) => m
            .metadata
            .get(schemas::recording::KEY_LABEL)
            .and_then(|l| Label::parse(l)),
        _ => None,
    }
}

/// Reads, aligns and decodes one recording, writing its ACT file when `act` is given
/// (otherwise every frame is still decoded, so an episode that converts here converts in
/// the LeRobot pass too). Returns the rows without images.
fn convert(path: &Path, opts: &BuildOpts, act: Option<&Path>) -> Result<Episode> {
    let p = prepare(path, opts)?;
    let ep = p.low_dim(opts.preprocess.arms);
    match act {
        Some(out) => act_hdf5::write_act(out, &ep, &p, path, opts)?,
        None => p.for_each_block(path, opts.resize.is_some(), |_, _, _| Ok(()))?,
    }
    Ok(ep)
}
