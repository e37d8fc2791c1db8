//! The classic PSM with a Large Needle Driver: joint names and joint limits, written once
//! here for every crate (the simulator clips to them, the runner's safety gate clamps to
//! them). Every array is indexed like [`PSM_JOINT_NAMES`]: the 6 arm joints, then the jaw.

/// Number of joints per PSM in every record: 6 arm joints plus the jaw.
pub const PSM_JOINTS: usize = 7;

/// Index of the jaw in [`PSM_JOINT_NAMES`] and the limit arrays; the arm joints come before
/// it (`..PSM_JAW` are the joints `measured_js` reports, the jaw has its own `jaw/measured_js`).
pub const PSM_JAW: usize = 6;

/// Joint names of a PSM as dVRK ≥ 2.3 `measured_js` reports them with a tool engaged
/// (2.2 prefixed them with `outer_`), plus the jaw from `jaw/measured_js`.
pub const PSM_JOINT_NAMES: [&str; PSM_JOINTS] = [
    "yaw",
    "pitch",
    "insertion",
    "roll",
    "wrist_pitch",
    "wrist_yaw",
    "jaw",
];

/// Lowest position per joint, rad (insertion: m). Classic PSM (dvrk.md §2.3,
/// `share/kinematic/PSM.json`) with a Large Needle Driver 400006 (its jaw limits last).
pub const PSM_JOINT_MIN: [f64; PSM_JOINTS] = [
    -1.588, -0.925025, 0.0, -4.53786, -1.39626, -1.39626, -0.698132,
];

/// Highest position per joint, rad (insertion: m); same source as [`PSM_JOINT_MIN`].
pub const PSM_JOINT_MAX: [f64; PSM_JOINTS] =
    [1.588, 0.925025, 0.24, 4.53786, 1.39626, 1.39626, 1.39626];
