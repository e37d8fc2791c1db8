//! `recover`: an unfinished or damaged MCAP (crash, kill, full disk) to a valid, indexed
//! file with every complete chunk and every complete message outside chunks.
//!
//! The input is walked record by record by its framing (opcode u8, length u64 LE, body),
//! so the offset where it stops is known. A chunk that fails to decompress or parse is
//! skipped whole and the walk goes on (its framing is intact); a record whose length runs
//! past the end of the file (the open chunk of a crash) or whose body does not parse ends
//! the walk. Schemas and channels keep their ids; metadata and attachments are copied.

use std::collections::BTreeMap;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use anyhow::{Context, Result};
use mcap::records::Record;
use serde::Serialize;

/// What `recover` kept and lost.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct RecoverReport {
    pub input_bytes: u64,
    pub chunks_kept: u64,
    pub chunks_damaged: u64,
    pub messages_kept: u64,
    /// Messages in kept chunks per topic.
    pub messages_by_topic: BTreeMap<String, u64>,
    pub metadata_kept: u64,
    pub attachments_kept: u64,
    /// The input had its data end / footer: nothing was lost.
    pub was_finished: bool,
    /// Bytes after the last complete record (the open chunk, a torn record).
    pub bytes_lost: u64,
    /// Why the walk stopped early, if it did.
    pub stopped: Option<String>,
    /// Messages whose channel was never defined (dropped).
    pub orphan_messages: u64,
    /// Why each skipped chunk was not read, when it was judged before reading.
    pub damage: Vec<String>,
}

impl RecoverReport {
    /// Nothing was lost.
    pub fn lossless(&self) -> bool {
        self.was_finished && self.chunks_damaged == 0 && self.orphan_messages == 0
    }

    pub fn text(&self) -> String {
        let mut s = format!(
            "kept {} messages in {} chunks, {} metadata records, {} attachments\n",
            self.messages_kept, self.chunks_kept, self.metadata_kept, self.attachments_kept
        );
        for (t, n) in &self.messages_by_topic {
            s += &format!("  {t}: {n}\n");
        }
        if self.lossless() {
            s += "nothing lost: the input was a finished file\n";
        } else {
            s += &format!(
                "lost: {} bytes at the end{}{}\n",
                self.bytes_lost,
                if self.chunks_damaged > 0 {
                    format!(", {} damaged chunks", self.chunks_damaged)
                } else {
                    String::new()
                },
                self.stopped
                    .as_ref()
                    .map(|r| format!(" ({r})"))
                    .unwrap_or_default()
            );
        }
        for d in &self.damage {
            s += &format!("  {d}\n");
        }
        s
    }
}

struct Out<W: Write + Seek> {
    w: mcap::Writer<W>,
    schemas: BTreeMap<u16, ()>,
    channels: BTreeMap<u16, String>,
    pending_channels: BTreeMap<u16, mcap::records::Channel>,
}

/// Recovers `input` into `output`.
pub fn recover_file(input: &Path, output: &Path) -> Result<RecoverReport> {
    let buf = std::fs::read(input).with_context(|| format!("{}: cannot read", input.display()))?;
    if buf.len() < 8 || &buf[..8] != mcap::MAGIC {
        anyhow::bail!("{}: not an MCAP file (no MCAP magic)", input.display());
    }
    let f = std::fs::File::create(output)
        .with_context(|| format!("{}: cannot create", output.display()))?;
    let mut w = BufWriter::new(f);
    let rep = recover_bytes(&buf, &mut w)?;
    w.flush()?;
    Ok(rep)
}

/// Recovers an MCAP held in memory into any seekable writer.
pub fn recover_bytes<W: Write + Seek>(buf: &[u8], w: W) -> Result<RecoverReport> {
    let mut rep = RecoverReport {
        input_bytes: buf.len() as u64,
        ..RecoverReport::default()
    };

    let mut profile = String::new();
    // Peek at the header for the profile (first record after the magic).
    if let Some((0x01, body, _)) = frame(buf, 8) {
        if let Ok(Record::Header(h)) = mcap::parse_record(0x01, body) {
            profile = h.profile;
        }
    }
    let opts = mcap::WriteOptions::new()
        .profile(profile)
        .compression(Some(mcap::Compression::Zstd))
        .compression_threads(0);
    let mut out = Out {
        w: opts.create(w)?,
        schemas: BTreeMap::new(),
        channels: BTreeMap::new(),
        pending_channels: BTreeMap::new(),
    };
    let mut pos = 8usize;
    loop {
        let Some((op, body, next)) = frame(buf, pos) else {
            if pos < buf.len() {
                rep.stopped = Some(format!(
                    "record at byte {pos} is cut off ({} bytes left)",
                    buf.len() - pos
                ));
            }
            break;
        };
        if op == 0x0F || op == 0x02 {
            // The data ends here; the summary after it is rebuilt, not copied. Bytes
            // appended after the footer, or a cut summary, make the input unfinished
            // (readers that seek from the end refuse it) though no message is lost.
            match schemas::mcap_bounds::ending(buf) {
                Ok(()) => {
                    rep.was_finished = true;
                    pos = buf.len();
                }
                Err(why) => rep.stopped = Some(format!("after the data end at byte {pos}: {why}")),
            }
            break;
        }
        let rec = match mcap::parse_record(op, body) {
            Ok(r) => r,
            Err(e) => {
                rep.stopped = Some(format!(
                    "record at byte {pos} (opcode {op:#04x}) does not parse: {e}"
                ));
                break;
            }
        };
        let distrust = match rec {
            Record::Chunk { .. } => schemas::mcap_bounds::chunk_problem(body),
            _ => None,
        };
        match rec {
            // A chunk that lies about its size or holds damaged records is skipped
            // whole, unread: the mcap library would reserve what it declares.
            Record::Chunk { .. } if distrust.is_some() => {
                rep.chunks_damaged += 1;
                rep.damage.push(format!(
                    "chunk at byte {pos}: {}",
                    distrust.unwrap_or_default()
                ));
            }
            Record::Chunk { header, data } => {
                // Decode the whole chunk first: a damaged chunk is skipped whole.
                let inner: Result<Vec<Record>, _> =
                    mcap::read::ChunkReader::new(header, &data).and_then(|r| r.collect());
                match inner {
                    Ok(records) => {
                        for r in records {
                            put(&mut out, &mut rep, r)?;
                        }
                        rep.chunks_kept += 1;
                    }
                    Err(_) => rep.chunks_damaged += 1,
                }
            }
            r => put(&mut out, &mut rep, r)?,
        }
        pos = next;
    }
    rep.bytes_lost = (buf.len() - pos.min(buf.len())) as u64;
    if rep.was_finished {
        rep.bytes_lost = 0;
    }
    out.w.finish()?;
    Ok(rep)
}

/// The record framed at `pos`: (opcode, body, next position), if complete.
fn frame(buf: &[u8], pos: usize) -> Option<(u8, &[u8], usize)> {
    let head = buf.get(pos..pos.checked_add(9)?)?;
    let op = head[0];
    let len = u64::from_le_bytes(head[1..9].try_into().ok()?);
    let end = (pos as u64 + 9).checked_add(len)?;
    if end > buf.len() as u64 {
        return None;
    }
    Some((op, &buf[pos + 9..end as usize], end as usize))
}

fn put<W: Write + Seek>(out: &mut Out<W>, rep: &mut RecoverReport, r: Record) -> Result<()> {
    match r {
        Record::Schema { header, data }
            if header.id != 0 && !out.schemas.contains_key(&header.id) =>
        {
            out.w
                .add_schema_with_id(header.id, &header.name, &header.encoding, &data)?;
            out.schemas.insert(header.id, ());
        }
        Record::Channel(c) if !out.channels.contains_key(&c.id) => {
            if c.schema_id == 0 || out.schemas.contains_key(&c.schema_id) {
                out.w.add_channel_with_id(
                    c.id,
                    c.schema_id,
                    &c.topic,
                    &c.message_encoding,
                    &c.metadata,
                )?;
                out.channels.insert(c.id, c.topic.clone());
            } else {
                out.pending_channels.insert(c.id, c);
            }
        }
        Record::Message { header, data } => {
            if !out.channels.contains_key(&header.channel_id) {
                // A channel whose schema came later (unusual): try again now.
                if let Some(c) = out.pending_channels.remove(&header.channel_id) {
                    if out.schemas.contains_key(&c.schema_id) {
                        out.w.add_channel_with_id(
                            c.id,
                            c.schema_id,
                            &c.topic,
                            &c.message_encoding,
                            &c.metadata,
                        )?;
                        out.channels.insert(c.id, c.topic.clone());
                    }
                }
            }
            match out.channels.get(&header.channel_id) {
                Some(topic) => {
                    out.w.write_to_known_channel(&header, &data)?;
                    rep.messages_kept += 1;
                    *rep.messages_by_topic.entry(topic.clone()).or_default() += 1;
                }
                None => rep.orphan_messages += 1,
            }
        }
        Record::Metadata(m) => {
            out.w.write_metadata(&m)?;
            rep.metadata_kept += 1;
        }
        Record::Attachment { header, data, .. } => {
            out.w.attach(&mcap::Attachment {
                log_time: header.log_time,
                create_time: header.create_time,
                name: header.name,
                media_type: header.media_type,
                data,
            })?;
            rep.attachments_kept += 1;
        }
        _ => {}
    }
    Ok(())
}
