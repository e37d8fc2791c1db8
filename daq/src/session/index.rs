//! `session.json`, and beside it rosbag2's `metadata.yaml` (so ROS 2 tools open the
//! session folder as a bag of its episodes), both rewritten atomically (temporary file,
//! fsync, rename, fsync of the folder) after every change, so a crash leaves the old or
//! the new file, never half.

use schemas::recording::{SessionIndex, SESSION_INDEX};
use schemas::rosbag2::{self, BagFile};
use std::io::Write;
use std::path::Path;

/// Writes `index` as `<dir>/session.json`, then, once an episode is closed, the bag's
/// `<dir>/metadata.yaml`. session.json is the authority: it is written first, and an
/// error names the file that could not be written.
pub fn write_atomic(dir: &Path, index: &SessionIndex) -> std::io::Result<()> {
    let mut text = serde_json::to_vec_pretty(index).map_err(std::io::Error::other)?;
    text.push(b'\n');
    replace(dir, SESSION_INDEX, &text)?;
    if index.episodes.is_empty() {
        return Ok(());
    }
    let files: Vec<BagFile> = index.episodes.iter().map(BagFile::from_entry).collect();
    let yaml = rosbag2::metadata_yaml(&files).map_err(std::io::Error::other)?;
    replace(dir, rosbag2::METADATA_FILE, yaml.as_bytes())
        .map_err(|e| std::io::Error::new(e.kind(), format!("{}: {e}", rosbag2::METADATA_FILE)))
}

/// Replaces `<dir>/<name>` with `bytes`, atomically.
fn replace(dir: &Path, name: &str, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = dir.join(format!("{name}.tmp"));
    let path = dir.join(name);
    let r = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, &path)
    })();
    if r.is_err() {
        // The old file stays as it was; do not leave a partial copy beside it.
        let _ = std::fs::remove_file(&tmp);
    }
    r?;
    std::fs::File::open(dir)?.sync_all()
}

/// Reads `<dir>/session.json`.
pub fn read(dir: &Path) -> std::io::Result<SessionIndex> {
    let text = std::fs::read(dir.join(SESSION_INDEX))?;
    serde_json::from_slice(&text).map_err(std::io::Error::other)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_no_tmp_left() {
        let dir = std::env::temp_dir().join(format!("daq-index-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let idx = SessionIndex {
            session: "s".into(),
            operator: "o".into(),
            tissue: "t".into(),
            software_version: "v".into(),
            created_ns: 1,
            episodes: Vec::new(),
            log_lines_dropped: 0,
        };
        write_atomic(&dir, &idx).unwrap();
        write_atomic(&dir, &idx).unwrap();
        assert_eq!(read(&dir).unwrap(), idx);
        assert!(!dir.join("session.json.tmp").exists());
        // No episode yet: no bag to describe.
        assert!(!dir.join(rosbag2::METADATA_FILE).exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
