//! Scenario files: defaults everywhere, shipped examples parse, unknown keys refused.

use sim::Scenario;

#[test]
fn empty_file_is_the_default_rig() {
    assert_eq!(Scenario::from_toml("").unwrap(), Scenario::default());
}

#[test]
fn default_round_trips_and_shipped_files_parse() {
    let text = toml::to_string(&Scenario::default()).unwrap();
    assert_eq!(Scenario::from_toml(&text).unwrap(), Scenario::default());
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios");
    let d = Scenario::from_file(&dir.join("default.toml")).unwrap();
    assert_eq!(d, Scenario::default());
    let f = Scenario::from_file(&dir.join("faulty.toml")).unwrap();
    assert_eq!(f.ati.rate_hz, 7000.0);
    assert_eq!(f.faults["psm1"].stall_ms, 200);
    assert_eq!(f.dvrk, Scenario::default().dvrk);
}

#[test]
fn typos_are_errors() {
    assert!(Scenario::from_toml("[ati]\nrate = 800\n").is_err());
    assert!(Scenario::from_toml("[faults.ati]\nlos = 0.1\n").is_err());
}
