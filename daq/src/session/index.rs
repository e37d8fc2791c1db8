//! `session.json`, rewritten atomically (temporary file, fsync, rename, fsync of the
//! folder) after every change, so a crash leaves the old or the new index, never half.

use schemas::recording::{SessionIndex, SESSION_INDEX};
use std::io::Write;
use std::path::Path;

/// Writes `index` as `<dir>/session.json`.
pub fn write_atomic(dir: &Path, index: &SessionIndex) -> std::io::Result<()> {
    let tmp = dir.join(format!("{SESSION_INDEX}.tmp"));
    let path = dir.join(SESSION_INDEX);
    let r = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        let text = serde_json::to_vec_pretty(index).map_err(std::io::Error::other)?;
        f.write_all(&text)?;
        f.write_all(b"\n")?;
        f.sync_all()?;
        std::fs::rename(&tmp, &path)
    })();
    if r.is_err() {
        // The old index stays as it was; do not leave a partial copy beside it.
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
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
