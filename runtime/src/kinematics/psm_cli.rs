//! Pure functions behind `haptics psm`: joint-list parsing and JSON output of FK and wrenches.

use super::psm::{Arm, Psm, Tool, WrenchFrame};
use serde_json::{Value, json};

/// Why a comma-separated joint list could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum JointListError {
    /// The list has the wrong number of items.
    #[error("expected {expected} comma-separated values, got {got}")]
    WrongCount {
        /// Items required.
        expected: usize,
        /// Items given.
        got: usize,
    },
    /// One item is not a finite number.
    #[error("item {position} of {expected} (`{item}`) is not a finite number")]
    BadItem {
        /// 1-based position in the list.
        position: usize,
        /// Items required.
        expected: usize,
        /// The offending text.
        item: String,
    },
}

/// Names of the six chain joints, in order (dVRK: outer yaw, outer pitch, insertion, outer roll,
/// wrist pitch, wrist yaw).
pub const JOINT_NAMES: [&str; 6] =
    ["outer_yaw", "outer_pitch", "outer_insertion", "outer_roll", "wrist_pitch", "wrist_yaw"];

/// A joint position outside the arm's limits.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("joint {position} ({name}) = {value} {unit} is outside the {arm} limits {lo} … {hi} {unit}")]
pub struct JointLimitError {
    /// 1-based position in `--q`.
    pub position: usize,
    pub name: &'static str,
    pub value: f64,
    pub lo: f64,
    pub hi: f64,
    /// `m` for the insertion, `rad` otherwise.
    pub unit: &'static str,
    /// The arm's name.
    pub arm: &'static str,
}

/// Checks `q` against the joint limits of `arm` (insertion 0 … 0.24 m on a classic PSM,
/// 0 … 0.29 m on an S/Si PSM; see [`Psm::joint_limits`]); names the first joint outside.
pub fn check_joint_limits(arm: Arm, tool: Tool, q: &[f64; 6]) -> Result<(), JointLimitError> {
    let limits = Psm::new(arm, tool).joint_limits();
    for (i, (&value, (lo, hi))) in q.iter().zip(limits).enumerate() {
        if !(lo..=hi).contains(&value) {
            return Err(JointLimitError {
                position: i + 1,
                name: JOINT_NAMES[i],
                value,
                lo,
                hi,
                unit: if i == 2 { "m" } else { "rad" },
                arm: arm.name(),
            });
        }
    }
    Ok(())
}

/// Parses `"q1,q2,..."` (spaces allowed around items) into exactly `N` finite values.
pub fn parse_joint_list<const N: usize>(text: &str) -> Result<[f64; N], JointListError> {
    let got = text.split(',').count();
    if got != N {
        return Err(JointListError::WrongCount { expected: N, got });
    }
    let mut values = [0.0; N];
    for (i, (slot, item)) in values.iter_mut().zip(text.split(',')).enumerate() {
        let item = item.trim();
        *slot = item.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| JointListError::BadItem {
            position: i + 1,
            expected: N,
            item: item.to_owned(),
        })?;
    }
    Ok(values)
}

/// `{"position_m":[x,y,z],"rotation":[[..],[..],[..]]}`: the tip pose of `q` in the base frame.
pub fn fk_json(arm: Arm, tool: Tool, q: &[f64; 6]) -> Value {
    let tip = Psm::new(arm, tool).forward(q);
    let r = tip.rotation.to_rotation_matrix();
    let p = tip.translation.vector;
    json!({
        "position_m": [p.x, p.y, p.z],
        "rotation": (0..3).map(|i| [r[(i, 0)], r[(i, 1)], r[(i, 2)]]).collect::<Vec<_>>(),
    })
}

/// `{"force_n":[..],"torque_nm":[..],"frame":"body|base","damped":bool}`: the tip wrench that
/// explains `effort` at `q` (see [`Psm::wrench_from_efforts`]).
pub fn wrench_json(arm: Arm, tool: Tool, q: &[f64; 6], effort: &[f64; 6], frame: WrenchFrame) -> Value {
    let w = Psm::new(arm, tool).wrench_from_efforts(q, effort, frame);
    json!({
        "force_n": [w.force_n.x, w.force_n.y, w.force_n.z],
        "torque_nm": [w.torque_nm.x, w.torque_nm.y, w.torque_nm.z],
        "frame": frame.name(),
        "damped": w.damped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn joint_list_parses_and_names_the_bad_item() {
        assert_eq!(parse_joint_list::<3>(" 0.1, -2,3e-2 "), Ok([0.1, -2.0, 0.03]));
        assert_eq!(parse_joint_list::<6>("0,0,0.1"), Err(JointListError::WrongCount { expected: 6, got: 3 }));
        let err = parse_joint_list::<3>("0,abc,1").unwrap_err();
        assert_eq!(err, JointListError::BadItem { position: 2, expected: 3, item: "abc".into() });
        assert!(err.to_string().contains("item 2 of 3"), "{err}");
        assert!(matches!(parse_joint_list::<2>("1,NaN"), Err(JointListError::BadItem { position: 2, .. })));
        assert!(matches!(parse_joint_list::<2>("1,"), Err(JointListError::BadItem { position: 2, .. })));
    }

    #[test]
    fn joint_limits_name_the_joint_and_differ_by_arm() {
        let q = [0.0, 0.0, 0.26, 0.0, 0.0, 0.0];
        let err = check_joint_limits(Arm::Psm, Tool::Cadiere, &q).unwrap_err();
        assert_eq!((err.position, err.name, err.hi), (3, "outer_insertion", 0.24));
        assert!(err.to_string().contains("joint 3 (outer_insertion) = 0.26 m"), "{err}");
        assert!(check_joint_limits(Arm::PsmSi, Tool::Cadiere, &q).is_ok());
        let err = check_joint_limits(Arm::Psm, Tool::Cadiere, &[0.0, 0.0, 0.1, 0.0, 2.0, 0.0]).unwrap_err();
        assert_eq!(err.name, "wrist_pitch");
        assert!(check_joint_limits(Arm::Psm, Tool::Cadiere, &[0.0, 0.0, -0.01, 0.0, 0.0, 0.0]).is_err());
    }

    #[test]
    fn fk_json_reports_the_sanity_pose() {
        let v = fk_json(Arm::Psm, Tool::LargeNeedleDriver, &[0.0, 0.0, 0.12, 0.0, 0.0, 0.0]);
        let z = v["position_m"][2].as_f64().unwrap_or(f64::NAN);
        assert!((z + 0.1135).abs() < 1e-5, "{v}");
        assert_eq!(v["rotation"].as_array().map(Vec::len), Some(3));
        assert_eq!(v["rotation"][1].as_array().map(Vec::len), Some(3));
    }

    #[test]
    fn wrench_json_names_its_frame() {
        let q = [0.1, 0.1, 0.12, 0.0, 0.0, 0.0];
        let v = wrench_json(Arm::Psm, Tool::Cadiere, &q, &[0.0, 0.0, 1.0, 0.0, 0.0, 0.0], WrenchFrame::Base);
        assert_eq!(v["frame"], "base");
        assert_eq!(v["damped"], false);
        let f: Vec<f64> = v["force_n"].as_array().into_iter().flatten().filter_map(Value::as_f64).collect();
        // One newton of insertion effort is one newton along the shaft.
        assert!((f.iter().map(|x| x * x).sum::<f64>().sqrt() - 1.0).abs() < 1e-6, "{v}");
    }
}
