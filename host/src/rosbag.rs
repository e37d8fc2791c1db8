//! `host rosbag`: rosbag2's `metadata.yaml` for a folder of recordings, from the files
//! themselves (daq writes one while it records; this one is exact after `host recover`
//! and serves sessions recorded before daq wrote it).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use schemas::rosbag2::{self, BagFile};

/// What `write_metadata` did.
#[derive(Debug)]
pub struct BagSummary {
    pub metadata: PathBuf,
    pub files: Vec<String>,
    pub messages: u64,
    /// MCAP files left out, and why (unfinished: `host recover` them first).
    pub skipped: Vec<(String, String)>,
}

/// Writes `<dir>/metadata.yaml` describing every finished MCAP file in `dir`. An existing
/// metadata.yaml that forceact did not write is kept unless `force`.
pub fn write_metadata(dir: &Path, force: bool) -> Result<BagSummary> {
    let meta = dir.join(rosbag2::METADATA_FILE);
    if let Ok(old) = std::fs::read_to_string(&meta) {
        if !old.starts_with(rosbag2::MARKER) && !force {
            bail!(
                "{} exists and was not written by forceact (a ROS recorder's?); \
                 pass --force to replace it",
                meta.display()
            );
        }
    }
    let mut files = Vec::new();
    let skipped = finished_mcaps(dir, |name, _buf, s| {
        let (Some(start), Some(end)) = (s.start_ns, s.end_ns) else {
            return Ok(Some("no messages".into()));
        };
        let topics = s
            .channels
            .values()
            .filter(|c| c.count > 0)
            .map(|c| (c.topic.clone(), (c.schema.clone(), c.count)))
            .collect();
        files.push(BagFile {
            path: name.to_owned(),
            start_ns: start,
            duration_ns: end - start,
            topics,
        });
        Ok(None)
    })?;
    if files.is_empty() {
        bail!("{}: no finished MCAP file to describe", dir.display());
    }
    let yaml = rosbag2::metadata_yaml(&files)?;
    let tmp = dir.join(format!("{}.tmp", rosbag2::METADATA_FILE));
    std::fs::write(&tmp, yaml).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, &meta).with_context(|| format!("cannot write {}", meta.display()))?;
    Ok(BagSummary {
        metadata: meta,
        messages: files
            .iter()
            .map(|f| f.topics.values().map(|(_, n)| n).sum::<u64>())
            .sum(),
        files: files.into_iter().map(|f| f.path).collect(),
        skipped,
    })
}

/// Calls `each(name, bytes, scan)` for every finished MCAP file of `dir`, in name order,
/// one file in memory at a time; returns the files left out and why (unfinished or
/// damaged ones, and those `each` refuses by returning a reason).
pub(crate) fn finished_mcaps(
    dir: &Path,
    mut each: impl FnMut(&str, &[u8], &crate::read::Scan) -> Result<Option<String>>,
) -> Result<Vec<(String, String)>> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot list {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap") && p.is_file())
        .collect();
    paths.sort();
    let mut skipped = Vec::new();
    for p in &paths {
        let name = p
            .file_name()
            .and_then(|n| n.to_str())
            .context("a file name that is not UTF-8")?
            .to_owned();
        let buf = crate::read::read_bytes(p)?;
        let s = crate::read::scan(p, &buf, None);
        if !s.finished || s.error.is_some() {
            let why = s.error.unwrap_or_else(|| "unfinished".into());
            skipped.push((name, format!("{why}; `host recover` it first")));
            continue;
        }
        if let Some(why) = each(&name, &buf, &s).with_context(|| format!("{}", p.display()))? {
            skipped.push((name, why));
        }
    }
    Ok(skipped)
}
