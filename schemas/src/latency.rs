//! Per-device latency offsets: how long after the moment it shows a sample reaches daq
//! (a capture card delivers video tens of milliseconds late; dVRK labs measure this and
//! subtract it). daq subtracts the rig file's offset from each arrival stamp, so a
//! stamp is the time of what the sample shows, and writes the offsets it applied into
//! every episode (the [`META_LATENCY`] record); host reads them back and can replace
//! them with better-measured ones (`host build --latency`) without recording again.

use std::collections::BTreeMap;
use std::fmt;

use serde::{Deserialize, Serialize};

use crate::preprocess::EpisodeInput;

/// MCAP metadata record with the offsets daq applied, one key per [`Source`]
/// (`<source>_ns`, integer nanoseconds). A recording without it had none applied.
pub const META_LATENCY: &str = "forceact.latency";

/// Largest offset a rig file or `host build --latency` accepts, ms: beyond it the
/// number is a mistake (seconds typed as milliseconds), not a latency.
pub const MAX_LATENCY_MS: f64 = 1000.0;

/// A device whose samples share one latency.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Source {
    /// The F/T sensor (`/ati/wrench`).
    Ft,
    /// PSM1's joints, setpoints and operating state (one streamer datagram).
    Psm1,
    Psm2,
    /// Both eyes of the stereo camera.
    Camera,
}

impl Source {
    pub const ALL: [Source; 4] = [Source::Ft, Source::Psm1, Source::Psm2, Source::Camera];

    pub fn name(self) -> &'static str {
        match self {
            Source::Ft => "ft",
            Source::Psm1 => "psm1",
            Source::Psm2 => "psm2",
            Source::Camera => "camera",
        }
    }

    pub fn parse(s: &str) -> Option<Source> {
        Source::ALL.into_iter().find(|x| x.name() == s)
    }

    fn key(self) -> String {
        format!("{}_ns", self.name())
    }

    fn idx(self) -> usize {
        self as usize
    }
}

impl fmt::Display for Source {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LatencyError {
    #[error("latency {0:?}: not SOURCE=MS (SOURCE one of ft, psm1, psm2, camera)")]
    Syntax(String),
    #[error(
        "latency of {device}: {ms} ms is not a number of milliseconds in 0..={MAX_LATENCY_MS}"
    )]
    Range { device: Source, ms: f64 },
    #[error("{META_LATENCY} metadata: {key} = {value:?} is not a number of nanoseconds")]
    Metadata { key: String, value: String },
}

/// One offset per [`Source`], nanoseconds; zero where none is given. In JSON (reports,
/// dataset attributes): `{"camera": ns, "ft": ns, "psm1": ns, "psm2": ns}`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(into = "BTreeMap<String, u64>", try_from = "BTreeMap<String, u64>")]
pub struct Latencies([u64; 4]);

impl From<Latencies> for BTreeMap<String, u64> {
    fn from(l: Latencies) -> Self {
        l.by_name()
    }
}

impl TryFrom<BTreeMap<String, u64>> for Latencies {
    type Error = String;

    fn try_from(m: BTreeMap<String, u64>) -> Result<Self, String> {
        let mut l = Latencies::default();
        for (k, ns) in m {
            let s = Source::parse(&k).ok_or_else(|| format!("unknown latency source {k:?}"))?;
            l.set(s, ns);
        }
        Ok(l)
    }
}

/// Milliseconds (as a rig file or a flag gives them) to nanoseconds, checked.
pub fn ms_to_ns(source: Source, ms: f64) -> Result<u64, LatencyError> {
    if !(ms.is_finite() && (0.0..=MAX_LATENCY_MS).contains(&ms)) {
        return Err(LatencyError::Range { device: source, ms });
    }
    Ok((ms * 1e6).round() as u64)
}

impl Latencies {
    pub fn get(&self, s: Source) -> u64 {
        self.0[s.idx()]
    }

    pub fn set(&mut self, s: Source, ns: u64) {
        self.0[s.idx()] = ns;
    }

    /// Each source's name and offset, ns (for reports).
    pub fn by_name(&self) -> BTreeMap<String, u64> {
        Source::ALL
            .into_iter()
            .map(|s| (s.name().to_owned(), self.get(s)))
            .collect()
    }

    pub fn max_ns(&self) -> u64 {
        self.0.iter().copied().max().unwrap_or(0)
    }

    /// The [`META_LATENCY`] record's map: every source, zeros included, so a reader can
    /// tell "none applied" from "not recorded".
    pub fn to_metadata(&self) -> BTreeMap<String, String> {
        Source::ALL
            .into_iter()
            .map(|s| (s.key(), self.get(s).to_string()))
            .collect()
    }

    /// Reads a [`META_LATENCY`] map; a missing key is zero (a source the rig did not
    /// have), unknown keys are ignored (a later version's sources).
    pub fn from_metadata(m: &BTreeMap<String, String>) -> Result<Self, LatencyError> {
        let mut l = Latencies::default();
        for s in Source::ALL {
            if let Some(v) = m.get(&s.key()) {
                let ns = v
                    .trim()
                    .parse::<u64>()
                    .map_err(|_| LatencyError::Metadata {
                        key: s.key(),
                        value: v.clone(),
                    })?;
                l.set(s, ns);
            }
        }
        Ok(l)
    }

    /// These offsets with `overrides` (from [`parse_override`]) in place of theirs.
    pub fn with(&self, overrides: &[(Source, u64)]) -> Latencies {
        let mut l = *self;
        for &(s, ns) in overrides {
            l.set(s, ns);
        }
        l
    }
}

/// One `SOURCE=MS` argument (`camera=35`, `psm1=2.5`), checked.
pub fn parse_override(arg: &str) -> Result<(Source, u64), LatencyError> {
    let syntax = || LatencyError::Syntax(arg.to_owned());
    let (k, v) = arg.split_once('=').ok_or_else(syntax)?;
    let s = Source::parse(k.trim()).ok_or_else(syntax)?;
    let ms: f64 = v.trim().parse().map_err(|_| syntax())?;
    Ok((s, ms_to_ns(s, ms)?))
}

impl fmt::Display for Latencies {
    /// `ft 0 ms, psm1 0 ms, psm2 0 ms, camera 35 ms`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, s) in Source::ALL.into_iter().enumerate() {
            let sep = if i == 0 { "" } else { ", " };
            write!(f, "{sep}{s} {} ms", self.get(s) as f64 / 1e6)?;
        }
        Ok(())
    }
}

/// Re-stamps a recording's streams from the offsets daq applied (`recorded`) to
/// `wanted`: each stamp moves by `recorded − wanted` (a larger latency moves the samples
/// earlier). Every sample of a source moves alike, so each stream stays in order.
pub fn restamp<I>(input: &mut EpisodeInput<I>, recorded: &Latencies, wanted: &Latencies) {
    let delta = |s: Source| recorded.get(s) as i128 - wanted.get(s) as i128;
    let mv = |t: &mut u64, d: i128| *t = (*t as i128 + d).clamp(0, u64::MAX as i128) as u64;
    let d = delta(Source::Ft);
    input.wrench.iter_mut().for_each(|w| mv(&mut w.t_ns, d));
    for (src, measured, setpoint) in [
        (Source::Psm1, &mut input.psm1, &mut input.psm1_setpoint),
        (Source::Psm2, &mut input.psm2, &mut input.psm2_setpoint),
    ] {
        let d = delta(src);
        measured.iter_mut().for_each(|j| mv(&mut j.t_ns, d));
        setpoint.iter_mut().for_each(|j| mv(&mut j.t_ns, d));
    }
    let d = delta(Source::Camera);
    for eye in [&mut input.left, &mut input.right] {
        eye.iter_mut().for_each(|f| mv(&mut f.t_ns, d));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::preprocess::{FrameIn, JointsIn, WrenchIn};

    #[test]
    fn metadata_round_trips_and_a_missing_key_is_zero() {
        let mut l = Latencies::default();
        l.set(Source::Camera, 35_000_000);
        l.set(Source::Psm2, 1);
        let m = l.to_metadata();
        assert_eq!(m.len(), 4);
        assert_eq!(m["camera_ns"], "35000000");
        assert_eq!(Latencies::from_metadata(&m), Ok(l));
        let only = BTreeMap::from([("camera_ns".to_string(), "7".to_string())]);
        assert_eq!(Latencies::from_metadata(&only).unwrap().get(Source::Ft), 0);
        let bad = BTreeMap::from([("ft_ns".to_string(), "-3".to_string())]);
        assert!(matches!(
            Latencies::from_metadata(&bad),
            Err(LatencyError::Metadata { .. })
        ));
    }

    #[test]
    fn json_is_a_map_by_source_name() {
        let mut l = Latencies::default();
        l.set(Source::Camera, 35);
        let j = serde_json::to_string(&l).unwrap();
        assert_eq!(j, r#"{"camera":35,"ft":0,"psm1":0,"psm2":0}"#);
        assert_eq!(serde_json::from_str::<Latencies>(&j).unwrap(), l);
        assert!(serde_json::from_str::<Latencies>(r#"{"lidar":1}"#).is_err());
    }

    #[test]
    fn arguments_are_checked() {
        assert_eq!(
            parse_override("camera=35.5"),
            Ok((Source::Camera, 35_500_000))
        );
        assert_eq!(parse_override(" psm2 = 0 "), Ok((Source::Psm2, 0)));
        for bad in ["camera", "lidar=3", "camera=x", "=3"] {
            assert!(
                matches!(parse_override(bad), Err(LatencyError::Syntax(_))),
                "{bad}"
            );
        }
        for bad in ["ft=-1", "ft=1001", "ft=NaN", "ft=inf"] {
            assert!(
                matches!(parse_override(bad), Err(LatencyError::Range { .. })),
                "{bad}"
            );
        }
        let mut rec = Latencies::default();
        rec.set(Source::Ft, 5);
        let l = rec.with(&[(Source::Camera, 9), (Source::Camera, 7)]);
        assert_eq!(
            (l.get(Source::Ft), l.get(Source::Camera)),
            (5, 7),
            "the last one given wins"
        );
    }

    #[test]
    fn restamp_moves_each_source_by_its_difference_only() {
        let mut input = EpisodeInput::<()>::default();
        input.wrench.push(WrenchIn {
            t_ns: 1_000,
            wrench: [0.0; 6],
        });
        let j = |t| JointsIn {
            t_ns: t,
            position: [0.0; 7],
            velocity: [0.0; 7],
        };
        input.psm1.push(j(2_000));
        input.psm1_setpoint.push(j(2_500));
        input.psm2.push(j(3_000));
        input.left.push(FrameIn {
            t_ns: 4_000,
            image: (),
        });
        input.right.push(FrameIn {
            t_ns: 4_100,
            image: (),
        });
        let mut recorded = Latencies::default();
        recorded.set(Source::Camera, 300);
        let mut wanted = recorded;
        wanted.set(Source::Camera, 1_000); // measured later: 700 ns more
        wanted.set(Source::Psm1, 50);
        restamp(&mut input, &recorded, &wanted);
        assert_eq!(input.wrench[0].t_ns, 1_000);
        assert_eq!(
            (input.psm1[0].t_ns, input.psm1_setpoint[0].t_ns),
            (1_950, 2_450)
        );
        assert_eq!(input.psm2[0].t_ns, 3_000);
        assert_eq!((input.left[0].t_ns, input.right[0].t_ns), (3_300, 3_400));
        // And back: the recorded offsets restore the recorded stamps.
        restamp(&mut input, &wanted, &recorded);
        assert_eq!((input.psm1[0].t_ns, input.left[0].t_ns), (2_000, 4_000));
    }
}
