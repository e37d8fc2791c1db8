//! What an MCAP reader may believe of a file before it allocates: a chunk's header
//! declares its decompressed size, and the decoder reserves that much. A 64 KB file
//! declaring a 2 GiB chunk drove `host recover` to 23.6 GB; a 2 KB one cost 753 MB.
//!
//! The library also reserves the length a record declares before it knows whether the
//! bytes are there: a record inside a chunk, or at the cut-off end of a file, claiming
//! 2^40 bytes aborted the process at allocation (found by `daq/tests/fuzz_readers.rs`).
//!
//! [`trusted_len`] walks the top-level records by their framing (opcode u8, length u64
//! LE) and, inside each chunk (decompressed into at most its declared, bounded size),
//! the chunk's records; it returns where the first record that cannot be trusted begins:
//! a chunk declaring more than [`MAX_CHUNK_BYTES`], or more than [`MAX_CHUNK_RATIO`] times
//! its compressed size plus 1 MiB, or holding a record longer than what follows it; or a
//! record running past the end of the file. Readers hand the library only the bytes
//! before it, as if the file were cut there, and report why.

/// The largest decompressed chunk a reader accepts, bytes (daq writes 1 MiB chunks;
/// other writers use up to tens of MiB).
pub const MAX_CHUNK_BYTES: u64 = 256 << 20;
/// The largest decompressed/compressed ratio believed (zstd on sensor data: 2-20).
pub const MAX_CHUNK_RATIO: u64 = 1024;

const MAGIC_LEN: usize = 8;
const OP_CHUNK: u8 = 0x06;
const OP_DATA_END: u8 = 0x0F;

/// The length of `buf`'s prefix a reader may hand to the MCAP library, and, when it is
/// shorter than `buf`, the reason.
pub fn trusted_len(buf: &[u8]) -> (usize, Option<String>) {
    let mut pos = MAGIC_LEN;
    while let Some(head) = buf.get(pos..pos.saturating_add(9)) {
        let op = head[0];
        let len = u64::from_le_bytes(head[1..9].try_into().unwrap_or_default());
        if op == OP_DATA_END {
            break; // the summary section holds no chunks
        }
        let body_start = pos + 9;
        let Some(end) = (body_start as u64)
            .checked_add(len)
            .filter(|e| *e <= buf.len() as u64)
        else {
            // Cut off (a crash's open chunk) or lying: the library would reserve the
            // declared length before finding that the bytes are not there.
            return (
                pos,
                Some(format!(
                    "record at byte {pos} declares {len} bytes, {} are left (cut off)",
                    buf.len() - pos.min(buf.len())
                )),
            );
        };
        if op == OP_CHUNK {
            if let Some(reason) = chunk_problem(&buf[body_start..end as usize]) {
                return (pos, Some(format!("chunk at byte {pos}: {reason}")));
            }
        }
        pos = end as usize;
    }
    (buf.len(), None)
}

/// Why the chunk whose record body is `body` must not be handed to the mcap library,
/// if it must not (a reader that walks records itself may skip it and go on).
pub fn chunk_problem(body: &[u8]) -> Option<String> {
    chunk_oversized(body).or_else(|| chunk_records_lie(body))
}

/// Why a chunk record's body must not be decompressed, if it must not.
fn chunk_oversized(body: &[u8]) -> Option<String> {
    let u64_at = |o: usize| {
        body.get(o..o + 8)
            .map(|b| u64::from_le_bytes(b.try_into().unwrap_or_default()))
    };
    // start time, end time, uncompressed size, uncompressed crc (u32), compression
    // (u32-prefixed string), records (u64-prefixed bytes).
    let uncompressed = u64_at(16)?;
    let clen = body
        .get(28..32)
        .map(|b| u32::from_le_bytes(b.try_into().unwrap_or_default()) as usize)?;
    let compressed = u64_at(32usize.checked_add(clen)?)?;
    let limit = MAX_CHUNK_BYTES.min(
        compressed
            .saturating_mul(MAX_CHUNK_RATIO)
            .saturating_add(1 << 20),
    );
    (uncompressed > limit).then(|| {
        format!(
            "declares {uncompressed} decompressed bytes from {compressed} compressed (at most \
             {limit} are believed); the file is read up to it"
        )
    })
}

/// Why a chunk's records must not be read, if they must not: its header or data do not
/// fit its record, its zstd data does not decompress into its declared size, or one of
/// its records declares more bytes than follow it. A compression other than zstd or
/// none is left to the library, which refuses it cleanly.
fn chunk_records_lie(body: &[u8]) -> Option<String> {
    // A header that does not fit its record, or compressed bytes running past it, are
    // lies too: the library would reserve what they declare.
    let cut = || Some("its header or its compressed records run past the record".to_owned());
    let u64_at = |o: usize| {
        body.get(o..o.checked_add(8)?)
            .and_then(|b| b.try_into().ok())
            .map(u64::from_le_bytes)
    };
    let Some(uncompressed) = u64_at(16) else {
        return cut();
    };
    let Some(clen) = body
        .get(28..32)
        .and_then(|b| b.try_into().ok())
        .map(|b| u32::from_le_bytes(b) as usize)
    else {
        return cut();
    };
    let Some(compression) = body.get(32..32 + clen) else {
        return cut();
    };
    let at = 32 + clen;
    let Some(n) = u64_at(at) else {
        return cut();
    };
    let Some(data) = usize::try_from(n)
        .ok()
        .and_then(|n| body.get(at + 8..(at + 8).checked_add(n)?))
    else {
        return cut();
    };
    let owned;
    let records: &[u8] = match compression {
        b"" => data,
        // At most the declared size (bounded by chunk_oversized): a larger output fails.
        // A damaged stream too: the library's streaming decoder would hand it the
        // garbage it produced before failing, lengths and all.
        b"zstd" => match zstd::bulk::decompress(data, uncompressed as usize) {
            Ok(v) => {
                owned = v;
                &owned
            }
            Err(e) => return Some(format!("its zstd data does not decompress ({e})")),
        },
        _ => return None,
    };
    let mut pos = 0usize;
    while let Some(head) = records.get(pos..pos + 9) {
        let len = u64::from_le_bytes(head[1..9].try_into().ok()?);
        let left = (records.len() - pos - 9) as u64;
        if len > left {
            return Some(format!(
                "a record at byte {pos} of its records declares {len} bytes, {left} follow"
            ));
        }
        pos += 9 + len as usize;
    }
    None
}

const OP_FOOTER: u8 = 0x02;
/// A footer record: opcode, length 20, summary_start u64, summary_offset_start u64,
/// summary_crc u32.
const FOOTER_LEN: usize = 1 + 8 + 20;

/// Whether `buf` ends as a finished MCAP does: a Footer record, then the closing magic,
/// as the last bytes of the file, its offsets inside the file and its summary CRC (when
/// not 0) matching. A linear reader stops at the Data End record and would call a file
/// with bytes appended after its footer, or one cut inside its summary, finished; the
/// readers that seek to the footer from the end (the Python `mcap` library, Foxglove)
/// refuse both.
pub fn ending(buf: &[u8]) -> Result<(), String> {
    ending_of(buf.get(..MAGIC_LEN).unwrap_or_default(), buf, 0)
}

/// [`ending`] of a file whose first bytes are `head` and whose bytes from offset
/// `tail_at` to its end are `tail` (a reader that does not hold the whole file reads
/// these two). The summary must lie in `tail`.
pub fn ending_of(head: &[u8], tail: &[u8], tail_at: u64) -> Result<(), String> {
    let n = tail.len();
    if n < FOOTER_LEN + MAGIC_LEN
        || tail_at as usize + n < MAGIC_LEN + FOOTER_LEN + MAGIC_LEN
        || head.len() < MAGIC_LEN
        || tail[n - MAGIC_LEN..] != head[..MAGIC_LEN]
    {
        return Err(
            "the file does not end with the MCAP closing magic (cut off, or bytes \
                    appended after its footer)"
                .into(),
        );
    }
    let at = n - MAGIC_LEN - FOOTER_LEN;
    let f = &tail[at..n - MAGIC_LEN];
    let u64_at = |i: usize| u64::from_le_bytes(f[i..i + 8].try_into().unwrap_or_default());
    if f[0] != OP_FOOTER || u64_at(1) != 20 {
        return Err(
            "the closing magic is not preceded by a footer record (bytes appended \
                    after the file's end, or a damaged footer)"
                .into(),
        );
    }
    let (summary_start, offsets_start) = (u64_at(9), u64_at(17));
    let crc = u32::from_le_bytes(f[25..29].try_into().unwrap_or_default());
    let at_abs = tail_at + at as u64;
    let inside = |o: u64| o == 0 || (MAGIC_LEN as u64..=at_abs).contains(&o);
    if !inside(summary_start) || !inside(offsets_start) {
        return Err(format!(
            "the footer points outside the file (summary at {summary_start}, offsets at \
             {offsets_start}; the footer is at {at_abs})"
        ));
    }
    if summary_start != 0 && crc != 0 {
        let Some(from) = summary_start.checked_sub(tail_at) else {
            return Err(format!(
                "the footer's summary (at {summary_start}) starts before the data end \
                 (at {tail_at})"
            ));
        };
        // From the summary's start through the footer's summary_offset_start field.
        let covered = &tail[from as usize..at + 9 + 16];
        let actual = crc32fast::hash(covered);
        if actual != crc {
            return Err(format!(
                "the summary's CRC does not match (footer says {crc:#010x}, the bytes give \
                 {actual:#010x})"
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(uncompressed: u64, data: &[u8]) -> Vec<u8> {
        let mut body = Vec::new();
        body.extend(0u64.to_le_bytes());
        body.extend(1u64.to_le_bytes());
        body.extend(uncompressed.to_le_bytes());
        body.extend(0u32.to_le_bytes());
        // Uncompressed: the records (all-zero bytes frame as empty records) are walked.
        body.extend(0u32.to_le_bytes());
        body.extend((data.len() as u64).to_le_bytes());
        body.extend(data);
        let mut rec = vec![OP_CHUNK];
        rec.extend((body.len() as u64).to_le_bytes());
        rec.extend(body);
        rec
    }

    fn file(records: &[Vec<u8>]) -> Vec<u8> {
        let mut f = b"\x89MCAP0\r\n".to_vec();
        for r in records {
            f.extend(r);
        }
        f
    }

    #[test]
    fn honest_chunks_are_trusted_and_a_lying_one_ends_the_trusted_part() {
        let ok = chunk(3 << 20, &[0u8; 64 << 10]);
        let f = file(&[ok.clone(), ok.clone()]);
        assert_eq!(trusted_len(&f), (f.len(), None));
        // 2 GiB declared from 64 bytes: the trusted part ends where it begins.
        let liar = chunk(2 << 30, &[0u8; 64]);
        let f = file(&[ok.clone(), liar, ok.clone()]);
        let (n, why) = trusted_len(&f);
        assert_eq!(n, 8 + ok.len());
        assert!(why
            .unwrap()
            .contains("declares 2147483648 decompressed bytes"));
        // Over the absolute cap even with a plausible ratio.
        let big = chunk(MAX_CHUNK_BYTES + 1, &vec![0u8; 1 << 20]);
        assert_eq!(trusted_len(&file(&[big])).0, 8);
        // A record inside the chunk claiming more than follows it.
        let mut inner = vec![0x05u8];
        inner.extend((1u64 << 40).to_le_bytes());
        inner.extend([0u8; 16]);
        let (n, why) = trusted_len(&file(&[ok.clone(), chunk(25, &inner)]));
        assert_eq!(n, 8 + ok.len());
        assert!(why
            .unwrap()
            .contains("declares 1099511627776 bytes, 16 follow"));
        // A file cut inside a record: trusted up to that record.
        let f = file(&[ok.clone(), ok.clone()]);
        let (n, why) = trusted_len(&f[..f.len() - 10]);
        assert_eq!(n, 8 + ok.len());
        assert!(why.unwrap().contains("cut off"));
    }

    #[test]
    fn cut_and_garbage_input_never_panics() {
        let ok = chunk(1000, &[1u8; 100]);
        let f = file(&[ok]);
        for n in 0..f.len() {
            let _ = trusted_len(&f[..n]);
        }
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        for _ in 0..2000 {
            let mut g = b"\x89MCAP0\r\n".to_vec();
            for _ in 0..(x % 200) {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                g.push(x as u8);
            }
            let (n, _) = trusted_len(&g);
            assert!(n <= g.len());
        }
    }
}
