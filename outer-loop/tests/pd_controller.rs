//! Integration tests of the PD variant through the public `OuterController` API and the
//! TOML config.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use nalgebra::{UnitQuaternion, Vector3};
use outer_loop::{
    OuterConfig, OuterController, OuterInput, OuterStatus, OuterVariant, ReferenceSample,
    VehicleModel,
};

const MODEL: VehicleModel = VehicleModel {
    mass_kg: 1.0,
    gravity_m_s2: 9.8,
    min_thrust_n: 0.5,
    max_thrust_n: 27.0,
};

fn pd_cfg() -> OuterConfig {
    let s = r#"
controller = "pd"
tilt_limit_deg = 40.0
[pd]
kp_per_s2 = [4.0, 4.0, 6.0]
kd_per_s = [3.0, 3.0, 4.0]
"#;
    toml::from_str(s).unwrap()
}

#[test]
fn pd_config_parses_and_validates() {
    let cfg = pd_cfg();
    cfg.validate().unwrap();
    let c = OuterController::new(&cfg, &MODEL, 0.02).unwrap();
    assert_eq!(c.variant(), OuterVariant::Pd);
    assert_eq!(c.preview_len(), 1);
    assert_eq!(
        OuterVariant::from_code(OuterVariant::Psmc.code()),
        Some(OuterVariant::Psmc)
    );
    assert_eq!(OuterVariant::Mpc.name(), "mpc");
}

#[test]
fn unknown_key_is_rejected_and_ranges_name_the_key() {
    let bad = r#"
controller = "pd"
tilt_limit_deg = 40.0
tilt_limt_deg = 3.0
"#;
    assert!(toml::from_str::<OuterConfig>(bad).is_err());
    let mut cfg = pd_cfg();
    cfg.tilt_limit_deg = 95.0;
    let e = cfg.validate().unwrap_err();
    assert_eq!(e.key, "tilt_limit_deg");
    assert!(e.value.contains("95"));
    let mut cfg = pd_cfg();
    cfg.pd.as_mut().unwrap().kd_per_s[1] = -1.0;
    assert_eq!(cfg.validate().unwrap_err().key, "pd.kd_per_s");
    let mut cfg = pd_cfg();
    cfg.pd = None;
    assert_eq!(cfg.validate().unwrap_err().key, "pd");
}

#[test]
fn non_finite_input_gives_level_hover_target() {
    let mut c = OuterController::new(&pd_cfg(), &MODEL, 0.02).unwrap();
    let r = [ReferenceSample::hold(Vector3::new(0.0, 5.0, 0.0), 0.4)];
    let input = OuterInput {
        position_m: Vector3::new(f64::NAN, 0.0, 0.0),
        velocity_m_s: Vector3::zeros(),
        attitude: UnitQuaternion::identity(),
        reference: &r,
    };
    let out = c.step(&input, 0.02);
    assert_eq!(out.status, OuterStatus::NonFinite);
    assert!((out.target.thrust_n - 9.8).abs() < 1e-12);
    let (roll, pitch, yaw) = out.target.attitude.euler_angles();
    assert!(roll.abs() < 1e-12 && pitch.abs() < 1e-12 && (yaw - 0.4).abs() < 1e-12);
    assert_eq!(c.non_finite_count(), 1);
    let empty = OuterInput {
        reference: &[],
        ..input
    };
    assert_eq!(c.step(&empty, 0.02).status, OuterStatus::NonFinite);
}

#[test]
fn geometric_config_parses_validates_and_names_bad_keys() {
    let s = r#"
controller = "geometric"
tilt_limit_deg = 40.0
[geometric]
kx_per_s2 = [4.0, 4.0, 6.0]
kv_per_s = [3.2, 3.2, 4.0]
"#;
    let cfg: OuterConfig = toml::from_str(s).unwrap();
    cfg.validate().unwrap();
    let c = OuterController::new(&cfg, &MODEL, 0.02).unwrap();
    assert_eq!(c.variant(), OuterVariant::Geometric);
    assert_eq!(c.variant().name(), "geometric");
    assert_eq!(c.variant().code(), 3);
    assert_eq!(c.preview_len(), 1);
    // unknown key, zero gain, missing table
    assert!(toml::from_str::<OuterConfig>(&s.replace("kv_per_s", "kd_per_s")).is_err());
    let mut bad = cfg.clone();
    bad.geometric.as_mut().unwrap().kx_per_s2[2] = 0.0;
    let e = bad.validate().unwrap_err();
    assert_eq!(e.key, "geometric.kx_per_s2");
    assert!(e.allowed.contains("(0, 1000]"));
    let mut bad = cfg.clone();
    bad.geometric.as_mut().unwrap().kv_per_s[0] = f64::NAN;
    assert_eq!(bad.validate().unwrap_err().key, "geometric.kv_per_s");
    let mut bad = cfg;
    bad.geometric = None;
    assert_eq!(bad.validate().unwrap_err().key, "geometric");
}

#[test]
fn geometric_non_finite_input_gives_level_hover_target() {
    let s = r#"
controller = "geometric"
tilt_limit_deg = 40.0
[geometric]
kx_per_s2 = [4.0, 4.0, 6.0]
kv_per_s = [3.2, 3.2, 4.0]
"#;
    let mut c = OuterController::new(&toml::from_str(s).unwrap(), &MODEL, 0.02).unwrap();
    let r = [ReferenceSample::hold(Vector3::new(0.0, 5.0, 0.0), 0.4)];
    let input = OuterInput {
        position_m: Vector3::zeros(),
        velocity_m_s: Vector3::new(0.0, f64::INFINITY, 0.0),
        attitude: UnitQuaternion::identity(),
        reference: &r,
    };
    let out = c.step(&input, 0.02);
    assert_eq!(out.status, OuterStatus::NonFinite);
    assert!((out.target.thrust_n - 9.8).abs() < 1e-12);
    assert_eq!(c.non_finite_count(), 1);
}

#[test]
fn thrust_ceiling_holds_for_every_target_and_is_validated() {
    // GIVEN a 0.5 ceiling (13.5 N of the 27 N) and a reference 50 m above the vehicle
    let mut cfg = pd_cfg();
    cfg.thrust_limit_fraction = Some(0.5);
    let mut c = OuterController::new(&cfg, &MODEL, 0.02).unwrap();
    assert!((c.limits().max_thrust_n - 13.5).abs() < 1e-12);
    let r = [ReferenceSample::hold(Vector3::new(0.0, 0.0, 50.0), 0.0)];
    let input = OuterInput {
        position_m: Vector3::zeros(),
        velocity_m_s: Vector3::zeros(),
        attitude: UnitQuaternion::identity(),
        reference: &r,
    };
    // THEN the PD's full-thrust demand is cut at the ceiling
    assert!((c.step(&input, 0.02).target.thrust_n - 13.5).abs() < 1e-12);
    // AND a ceiling outside (0, 1], or one below the weight, is refused naming the key
    for bad in [0.0, 1.2, f64::NAN] {
        cfg.thrust_limit_fraction = Some(bad);
        assert_eq!(cfg.validate().unwrap_err().key, "thrust_limit_fraction");
    }
    cfg.thrust_limit_fraction = Some(0.3);
    assert!(
        OuterController::new(&cfg, &MODEL, 0.02).is_err(),
        "8.1 N < m g"
    );
}
