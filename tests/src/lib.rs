//! Helpers shared by the cross-process tests in `tests/tests/` and their helper binaries.

use bytemuck::{Pod, Zeroable};
use schemas::Sample;

/// A 64-byte sample whose every word derives from its sequence number, so a reader in
/// another process can tell a whole sample from a torn one.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
pub struct Checked64 {
    pub seq: u64,
    pub words: [u64; 6],
    pub check: u64,
}

impl Checked64 {
    pub fn new(seq: u64) -> Self {
        let mut words = [0; 6];
        let mut x = seq ^ 0xA5A5_A5A5_A5A5_A5A5;
        for w in &mut words {
            // splitmix64 step
            x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = x;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            *w = z ^ (z >> 31);
        }
        let check = words.iter().fold(seq, |a, w| a.rotate_left(13) ^ w);
        Checked64 { seq, words, check }
    }

    pub fn is_whole(&self) -> bool {
        *self == Checked64::new(self.seq)
    }
}

impl Sample for Checked64 {
    const TYPE_ID: u32 = 0xFFFE_0001;
    const NAME: &'static str = "Checked64";
}

/// What a stress reader prints as its last line (JSON).
#[derive(Debug, serde::Serialize, serde::Deserialize)]
pub struct ReaderReport {
    pub received: u64,
    pub lost: u64,
    /// Sum of the `lost_before` values the reader was handed.
    pub gaps_reported: u64,
    /// Sum of the gaps in sequence numbers the reader itself observed.
    pub gaps_seen: u64,
    pub torn: u64,
    pub out_of_order: u64,
    pub next_seq: u64,
}

/// A unique ring path in this user's ring folder (`/dev/shm/forceact-<uid>`) for one test.
pub fn shm_path(test: &str) -> std::path::PathBuf {
    daq::ring::default_dir().join(format!(
        "forceact-test-{test}-{}-{}",
        std::process::id(),
        schemas::clock::mono_now_ns()
    ))
}
