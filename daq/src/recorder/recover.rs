//! Reading back a recording that may have been cut short (crash, `kill -9`, full disk):
//! every message of every complete chunk, and the metadata records before the cut.
//!
//! An unfinished file has no summary, footer or end magic, and its last chunk is
//! unreadable (its header was never patched); everything before is intact. [`scan`]
//! reads such a file linearly and stops at the first bad record; [`recover`] rewrites
//! what it read as a complete, indexed MCAP (what `mcap recover` does), for the host
//! tool.

use mcap::read::Options;
use mcap::records::Metadata;
use std::collections::BTreeMap;
use std::path::Path;

/// One message as read back.
#[derive(Clone, Debug)]
pub struct ReadMessage {
    pub topic: String,
    pub log_time: u64,
    pub sequence: u32,
    pub data: Vec<u8>,
}

/// What a linear read of a (possibly unfinished) file found.
#[derive(Debug, Default)]
pub struct Scan {
    pub messages: Vec<ReadMessage>,
    pub metadata: Vec<Metadata>,
    /// The file ended early or in a bad record (an unfinished file).
    pub truncated: bool,
    /// Why reading stopped early.
    pub stop_reason: Option<String>,
}

impl Scan {
    /// Messages per topic.
    pub fn counts(&self) -> BTreeMap<String, u64> {
        let mut m = BTreeMap::new();
        for msg in &self.messages {
            *m.entry(msg.topic.clone()).or_insert(0) += 1;
        }
        m
    }

    /// The metadata record `name`.
    pub fn metadata(&self, name: &str) -> Option<&BTreeMap<String, String>> {
        self.metadata
            .iter()
            .rev()
            .find(|m| m.name == name)
            .map(|m| &m.metadata)
    }
}

/// Reads every message and metadata record up to the first unreadable record.
pub fn scan(bytes: &[u8]) -> Scan {
    let mut out = Scan::default();
    // Nothing past a chunk that lies about its size reaches the decoder.
    let whole = bytes;
    let (trusted, distrust) = schemas::mcap_bounds::trusted_len(whole);
    let bytes = &whole[..trusted];
    if let Some(why) = distrust {
        out.truncated = true;
        out.stop_reason = Some(why);
    }
    // Top-level records: metadata (outside chunks), and whether the end is intact.
    match mcap::read::LinearReader::new_with_options(bytes, Options::IgnoreEndMagic.into()) {
        Ok(reader) => {
            for r in reader {
                match r {
                    Ok(mcap::records::Record::Metadata(m)) => out.metadata.push(m),
                    Ok(mcap::records::Record::Footer(_)) => {}
                    Ok(_) => {}
                    Err(e) => {
                        out.truncated = true;
                        out.stop_reason = Some(e.to_string());
                        break;
                    }
                }
            }
        }
        Err(e) => {
            out.truncated = true;
            out.stop_reason = Some(e.to_string());
            return out;
        }
    }
    // A footer and closing magic at the very end, or the file is not finished (cut,
    // or bytes appended after its end).
    if let Err(why) = schemas::mcap_bounds::ending(whole) {
        out.truncated = true;
        out.stop_reason.get_or_insert(why);
    }
    if let Ok(stream) = mcap::MessageStream::new_with_options(bytes, Options::IgnoreEndMagic.into())
    {
        for m in stream {
            match m {
                Ok(m) => out.messages.push(ReadMessage {
                    topic: m.channel.topic.clone(),
                    log_time: m.log_time,
                    sequence: m.sequence,
                    data: m.data.into_owned(),
                }),
                Err(e) => {
                    out.truncated = true;
                    out.stop_reason.get_or_insert_with(|| e.to_string());
                    break;
                }
            }
        }
    }
    out
}

/// What [`recover`] did.
#[derive(Debug)]
pub struct Recovered {
    pub messages: u64,
    pub metadata: usize,
    /// The input was unfinished (some data at its end was dropped).
    pub lossy: bool,
    /// Why reading stopped before the end of the input, when a chunk lied about its size.
    pub distrusted: Option<String>,
    /// Why the input does not end as a finished file does (cut off, or bytes appended).
    pub unfinished: Option<String>,
}

/// Rewrites the readable part of `input` as a complete MCAP at `output` (same
/// profile, channels, schemas and metadata; zstd chunks).
pub fn recover(input: &Path, output: &Path) -> Result<Recovered, String> {
    let whole = std::fs::read(input).map_err(|e| format!("reading {}: {e}", input.display()))?;
    // Nothing past a chunk that lies about its size reaches the decoder.
    let (trusted, distrust) = schemas::mcap_bounds::trusted_len(&whole);
    let bytes = &whole[..trusted];
    let scan_meta = scan_metadata_only(bytes);
    let file =
        std::fs::File::create(output).map_err(|e| format!("creating {}: {e}", output.display()))?;
    let mut w = mcap::WriteOptions::new()
        .profile(schemas::topics::PROFILE)
        .compression_threads(0)
        .create(std::io::BufWriter::new(file))
        .map_err(|e| e.to_string())?;
    let mut n = 0u64;
    let unfinished = schemas::mcap_bounds::ending(&whole).err();
    let mut lossy = unfinished.is_some() || distrust.is_some();
    match mcap::MessageStream::new_with_options(bytes, Options::IgnoreEndMagic.into()) {
        Ok(stream) => {
            for m in stream {
                match m {
                    Ok(m) => {
                        w.write(&m).map_err(|e| e.to_string())?;
                        n += 1;
                    }
                    Err(_) => {
                        lossy = true;
                        break;
                    }
                }
            }
        }
        Err(e) => return Err(format!("{}: not an MCAP file: {e}", input.display())),
    }
    for m in &scan_meta {
        w.write_metadata(m).map_err(|e| e.to_string())?;
    }
    w.finish().map_err(|e| e.to_string())?;
    let f = w
        .into_inner()
        .into_inner()
        .map_err(|e| e.error().to_string())?;
    f.sync_all().map_err(|e| e.to_string())?;
    Ok(Recovered {
        messages: n,
        metadata: scan_meta.len(),
        lossy,
        distrusted: distrust,
        unfinished,
    })
}

fn scan_metadata_only(bytes: &[u8]) -> Vec<Metadata> {
    let mut v = Vec::new();
    if let Ok(reader) =
        mcap::read::LinearReader::new_with_options(bytes, Options::IgnoreEndMagic.into())
    {
        for r in reader {
            match r {
                Ok(mcap::records::Record::Metadata(m)) => v.push(m),
                Ok(_) => {}
                Err(_) => break,
            }
        }
    }
    v
}
