//! A LeRobot v3.0 dataset as `policy train --data`: converted once into ACT HDF5 by
//! `host convert` (its own process), then read as any ACT dataset.
//!
//! Why a process and not a reader here: v3.0 is parquet plus MP4 video, and host owns
//! those formats (its writer, its reader, FFmpeg's libraries); policy is also the runner
//! on the dVRK workstation, which should link neither parquet nor video codecs. The
//! conversion is kept beside the checkpoint and reused on `--resume` and by later runs
//! on the same dataset, as long as the dataset's `meta/info.json` is unchanged.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The converted dataset's folder inside `--out`.
pub const CONVERTED: &str = "dataset-act";
/// What a finished conversion writes last: the source and its info.json.
const DONE: &str = "converted-from.json";

/// Whether `dir` is a LeRobot v3.x dataset (its `meta/info.json` says so).
pub fn is_v3(dir: &Path) -> bool {
    std::fs::read(dir.join("meta/info.json"))
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .and_then(|v| v["codebase_version"].as_str().map(|s| s.starts_with("v3.")))
        .unwrap_or(false)
}

#[derive(Debug, thiserror::Error)]
pub enum ConvertError {
    #[error("{}: {what}: {source}", path.display())]
    Io {
        path: PathBuf,
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "cannot run `{}` to convert the LeRobot dataset: {source}; build it (`cargo build \
         --release -p host`) or name it with FORCEACT_HOST", host.display()
    )]
    NoHost {
        host: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("`host convert {}` failed ({status}):\n{stderr}", src.display())]
    Failed {
        src: PathBuf,
        status: std::process::ExitStatus,
        stderr: String,
    },
}

/// The `host` binary: `FORCEACT_HOST`, else the one beside this executable (a cargo
/// build puts every binary of the workspace in one folder), else `host` on PATH.
pub fn host_binary() -> PathBuf {
    if let Some(h) = std::env::var_os("FORCEACT_HOST") {
        return h.into();
    }
    std::env::current_exe()
        .ok()
        .and_then(|e| Some(e.parent()?.join("host")))
        .filter(|h| h.is_file())
        .unwrap_or_else(|| "host".into())
}

/// The ACT folder to train on for the v3.0 dataset `src`: `out/dataset-act/act`,
/// converted now unless a finished conversion of the same dataset is there.
pub fn prepare(src: &Path, out: &Path) -> Result<PathBuf, ConvertError> {
    let io = |path: &Path, what| {
        let path = path.to_owned();
        move |source| ConvertError::Io { path, what, source }
    };
    let info = std::fs::read(src.join("meta/info.json")).map_err(io(src, "meta/info.json"))?;
    let stamp = serde_json::json!({
        "source": std::fs::canonicalize(src).map_err(io(src, "the dataset folder"))?,
        "info": String::from_utf8_lossy(&info),
    });
    let dst = out.join(CONVERTED);
    let done = dst.join(DONE);
    if std::fs::read(&done)
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .is_some_and(|v| v == stamp)
    {
        tracing::info!(
            "LeRobot v3.0 dataset {} already converted in {}",
            src.display(),
            dst.display()
        );
        return Ok(dst.join("act"));
    }
    // A conversion cut short (or of another dataset) is redone from scratch.
    if dst.exists() {
        std::fs::remove_dir_all(&dst).map_err(io(&dst, "removing an old conversion"))?;
    }
    std::fs::create_dir_all(out).map_err(io(out, "creating the output folder"))?;
    let host = host_binary();
    tracing::info!(
        "converting the LeRobot v3.0 dataset {} to ACT HDF5 in {} ({} convert)",
        src.display(),
        dst.display(),
        host.display()
    );
    let o = Command::new(&host)
        .arg("convert")
        .arg(src)
        .arg("--out")
        .arg(&dst)
        .output()
        .map_err(|source| ConvertError::NoHost {
            host: host.clone(),
            source,
        })?;
    if !o.status.success() {
        return Err(ConvertError::Failed {
            src: src.to_owned(),
            status: o.status,
            stderr: String::from_utf8_lossy(&o.stderr).into_owned(),
        });
    }
    std::fs::write(&done, serde_json::to_vec_pretty(&stamp).expect("json"))
        .map_err(io(&done, "marking the conversion finished"))?;
    Ok(dst.join("act"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_v3_info_json_is_v3() {
        let d = tempfile::tempdir().unwrap();
        assert!(!is_v3(d.path()));
        std::fs::create_dir(d.path().join("meta")).unwrap();
        let info = d.path().join("meta/info.json");
        std::fs::write(&info, r#"{"codebase_version": "v2.1"}"#).unwrap();
        assert!(!is_v3(d.path()));
        std::fs::write(&info, r#"{"codebase_version": "v3.0"}"#).unwrap();
        assert!(is_v3(d.path()));
        std::fs::write(&info, "not json").unwrap();
        assert!(!is_v3(d.path()));
    }
}
