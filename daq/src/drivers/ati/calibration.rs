//! The calibration summary every ATI transport reports (counts per unit, units, where
//! it came from) and the unit names the sensors use, with their factors to N and N·m.

/// Where a [`Calibration`] came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum CalibrationSource {
    /// Read from the sensor's `netftapi2.xml`.
    Sensor,
    /// Given in the configuration (offline, or the sensor page was unreachable).
    Config,
    /// Read from the CAN board (its counts per unit, unit codes and matrix).
    Board,
}

impl CalibrationSource {
    /// How the recording's metadata names it.
    pub fn label(self) -> &'static str {
        match self {
            CalibrationSource::Sensor => "netftapi2.xml",
            CalibrationSource::Config => "rig file",
            CalibrationSource::Board => "board over CAN",
        }
    }
}

/// Counts-per-unit and units of the sensor's active configuration: what the recording's
/// metadata says of the calibration, whatever the transport (CAN keeps its 6×6 matrix
/// in [`super::can::CanCalibration`]).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Calibration {
    /// `cfgcpf`: counts per force unit.
    pub counts_per_force: f64,
    /// `cfgcpt`: counts per torque unit.
    pub counts_per_torque: f64,
    /// `scfgfu`, e.g. "N", "lbf".
    pub force_unit: String,
    /// `scfgtu`, e.g. "Nm", "Nmm", "lbf-in".
    pub torque_unit: String,
    pub source: CalibrationSource,
}

impl Calibration {
    /// A calibration given by hand (rig file), in N and N·m by default.
    pub fn offline(counts_per_force: f64, counts_per_torque: f64) -> Self {
        Calibration {
            counts_per_force,
            counts_per_torque,
            force_unit: "N".into(),
            torque_unit: "Nm".into(),
            source: CalibrationSource::Config,
        }
    }

    /// Newtons per count and newton-metres per count; checks that everything is usable.
    pub fn scales(&self) -> Result<(f64, f64), String> {
        for (name, v) in [
            ("counts per force", self.counts_per_force),
            ("counts per torque", self.counts_per_torque),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} is {v}; it must be a positive number"));
            }
        }
        let f = force_unit_to_newton(&self.force_unit)
            .ok_or_else(|| format!("unknown force unit {:?}", self.force_unit))?;
        let t = torque_unit_to_newton_metre(&self.torque_unit)
            .ok_or_else(|| format!("unknown torque unit {:?}", self.torque_unit))?;
        Ok((f / self.counts_per_force, t / self.counts_per_torque))
    }
}

fn unit_key(u: &str) -> String {
    u.chars()
        .filter(|c| c.is_ascii_alphanumeric())
        .collect::<String>()
        .to_ascii_lowercase()
}

/// Newtons per force unit as the Net F/T names them (`scfgfu`).
pub fn force_unit_to_newton(unit: &str) -> Option<f64> {
    Some(match unit_key(unit).as_str() {
        "n" => 1.0,
        "kn" => 1000.0,
        "lbf" | "lb" => 4.448_221_615_260_5,
        "klbf" => 4_448.221_615_260_5,
        "kgf" | "kg" => 9.806_65,
        "gf" | "g" => 0.009_806_65,
        _ => return None,
    })
}

/// Newton-metres per torque unit as the Net F/T names them (`scfgtu`).
pub fn torque_unit_to_newton_metre(unit: &str) -> Option<f64> {
    Some(match unit_key(unit).as_str() {
        "nm" => 1.0,
        "nmm" => 0.001,
        "knm" => 1000.0,
        "lbfin" | "lbin" => 0.112_984_829_027_616_7,
        "lbfft" | "lbft" => 1.355_817_948_331_400_4,
        "kgfcm" | "kgcm" => 0.098_066_5,
        "gfcm" | "gcm" => 0.000_098_066_5,
        _ => return None,
    })
}

/// The name of the force unit worth `newton` N (`"N"`, `"lbf"`, ...), or `"<x> N"`.
pub fn force_unit_named(newton: f64) -> String {
    ["N", "kN", "lbf", "klbf", "kgf", "gf"]
        .into_iter()
        .find(|u| force_unit_to_newton(u) == Some(newton))
        .map_or_else(|| format!("{newton} N"), str::to_owned)
}

/// The name of the torque unit worth `newton_metre` N·m, or `"<x> Nm"`.
pub fn torque_unit_named(newton_metre: f64) -> String {
    ["Nm", "Nmm", "kNm", "lbf-in", "lbf-ft", "kgf-cm", "gf-cm"]
        .into_iter()
        .find(|u| torque_unit_to_newton_metre(u) == Some(newton_metre))
        .map_or_else(|| format!("{newton_metre} Nm"), str::to_owned)
}
