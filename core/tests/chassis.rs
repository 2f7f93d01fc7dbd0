//! Behaviour of the ground-truth chassis against vehicle-dynamics theory (issue: foundation).

use dynadreamer_core::sim::chassis::{Action, Chassis};
use dynadreamer_core::sim::fleet::{self, Randomisation, VehicleInstance};
use dynadreamer_core::sim::maneuver::{self, RandomDriver};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn nominal(name: &str) -> VehicleInstance {
    VehicleInstance::nominal(&fleet::vehicle(name).unwrap())
}

#[test]
fn low_speed_circle_yaw_rate_is_kinematic_for_every_vehicle() {
    let speed = 3.5;
    for spec in fleet::fleet() {
        let v = VehicleInstance::nominal(&spec);
        let a_steer = maneuver::steer_for_lateral_accel(&v, speed, 0.5);
        let r = maneuver::steady_circle(&v, speed, a_steer);
        let error = (r.yaw_rate - r.kinematic_yaw_rate).abs() / r.kinematic_yaw_rate;
        assert!(
            error < 0.05,
            "{}: yaw rate {:.5} vs kinematic v·δ/L {:.5} ({:.1}% off)",
            spec.name,
            r.yaw_rate,
            r.kinematic_yaw_rate,
            100.0 * error
        );
    }
}

#[test]
fn understeer_gradient_follows_the_linear_model_of_theta() {
    let speed = 15.0;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut instances: Vec<VehicleInstance> = fleet::fleet()
        .iter()
        .map(VehicleInstance::nominal)
        .collect();
    instances.extend(
        fleet::fleet()
            .iter()
            .map(|s| VehicleInstance::randomised(s, &mut rng)),
    );
    for v in instances {
        let a_steer = maneuver::steer_for_lateral_accel(&v, speed, 1.5);
        let r = maneuver::steady_circle(&v, speed, a_steer);
        let linear = v.linear_understeer_gradient();
        let ratio = r.understeer_gradient / linear;
        assert!(
            linear > 0.0 && r.understeer_gradient > 0.0,
            "{}: K {} vs {}",
            v.base.name,
            r.understeer_gradient,
            linear
        );
        assert!(
            (0.75..1.5).contains(&ratio),
            "{} {:?}: measured K {:.2}°/g vs m/L(lr/Cf − lf/Cr) {:.2}°/g",
            v.base.name,
            v.randomisation,
            r.understeer_deg_per_g,
            linear.to_degrees() * fleet::GRAVITY
        );
    }
}

#[test]
fn microlino_turns_faster_than_fusorosa_for_the_same_command() {
    let micro = maneuver::steady_circle(&nominal("Microlino"), 10.0, 0.1);
    let bus = maneuver::steady_circle(&nominal("Fusorosa"), 10.0, 0.1);
    assert!(
        micro.yaw_rate > 1.5 * bus.yaw_rate,
        "Microlino {} vs Fusorosa {}",
        micro.yaw_rate,
        bus.yaw_rate
    );
}

#[test]
fn heavier_instance_responds_more_slowly() {
    let spec = fleet::vehicle("Model3").unwrap();
    let heavy = VehicleInstance::new(
        &spec,
        Randomisation {
            mass: 1.5,
            ..Randomisation::NONE
        },
    );
    let light = VehicleInstance::new(
        &spec,
        Randomisation {
            mass: 0.7,
            ..Randomisation::NONE
        },
    );
    let a_steer = maneuver::steer_for_lateral_accel(&light, 20.0, 2.0);
    let heavy = maneuver::step_steer(&heavy, 20.0, a_steer);
    let light = maneuver::step_steer(&light, 20.0, a_steer);
    assert!(
        heavy.response_time > light.response_time + 0.01,
        "90% response: mass ×1.5 {:.3} s vs ×0.7 {:.3} s",
        heavy.response_time,
        light.response_time
    );
}

#[test]
fn braking_distance_matches_the_brake_limit() {
    for spec in fleet::fleet() {
        let r = maneuver::brake(&VehicleInstance::nominal(&spec), 20.0);
        let error = (r.stopping_distance - r.ideal_distance).abs() / r.ideal_distance;
        assert!(
            error < 0.10,
            "{}: stopped in {:.2} m, v²/(2a) = {:.2} m",
            spec.name,
            r.stopping_distance,
            r.ideal_distance
        );
    }
}

#[test]
fn accelerates_to_twenty_metres_per_second() {
    for spec in fleet::fleet() {
        let r = maneuver::accelerate(&VehicleInstance::nominal(&spec), 20.0);
        // 0-72 km/h: a few seconds for sports sedans, well under 30 s for the slowest vehicle.
        assert!(
            r.time > 2.0 && r.time < 30.0,
            "{}: 0-20 m/s in {} s",
            spec.name,
            r.time
        );
    }
}

#[test]
fn random_actions_stay_finite_and_bounded_on_every_vehicle() {
    let steps = 100_000;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for (k, spec) in fleet::fleet().iter().enumerate() {
        let v = VehicleInstance::randomised(spec, &mut rng);
        let mut chassis = Chassis::new(v, 0.0, 0.0, 0.0, 0.0);
        let mut driver = RandomDriver::new(k as u64);
        let (mut max_speed, mut standstills) = (0.0f64, 0);
        for step in 0..steps {
            let ego = chassis.step(driver.next_action());
            let s = &chassis.state;
            let all =
                ego.to_array()
                    .into_iter()
                    .chain([s.x, s.y, s.yaw, s.steer_angle, s.drive_force]);
            for value in all {
                assert!(
                    value.is_finite(),
                    "{} step {step}: non-finite state {:?}",
                    spec.name,
                    chassis.state
                );
            }
            assert!(
                ego.vx >= 0.0 && ego.vx < 70.0,
                "{} step {step}: vx {}",
                spec.name,
                ego.vx
            );
            // Full lock at speed spins the vehicle (|vy| can then rival vx): bound the speed only.
            assert!(
                ego.speed() < 70.0 && ego.yaw_rate.abs() < 6.0,
                "{} step {step}: {:?}",
                spec.name,
                ego
            );
            max_speed = max_speed.max(ego.vx);
            standstills += usize::from(ego.vx == 0.0);
        }
        // The driver really visits standstill and speed.
        assert!(
            standstills > 100 && max_speed > 10.0,
            "{}: {standstills} standstill steps, top {max_speed}",
            spec.name
        );
    }
}

#[test]
fn left_steer_turns_left_and_right_steer_turns_right() {
    let v = nominal("TT");
    for (steer, sign) in [(0.2, 1.0), (-0.2, -1.0)] {
        let mut chassis = Chassis::new(v.clone(), 0.0, 0.0, 0.0, 12.0);
        for _ in 0..30 {
            chassis.step(Action::new(0.2, steer).unwrap());
        }
        assert!(
            chassis.state.yaw_rate * sign > 0.05,
            "steer {steer}: yaw rate {}",
            chassis.state.yaw_rate
        );
        assert!(chassis.state.y * sign > 0.5 && chassis.ego().ay * sign > 0.0);
    }
}

#[test]
fn imu_accelerations_match_finite_differences_of_velocity() {
    let mut chassis = Chassis::new(nominal("Sprinter"), 0.0, 0.0, 0.0, 8.0);
    for k in 0..100 {
        let before = chassis.state;
        let action = Action::clamped(
            if k % 40 < 20 { 0.8 } else { -0.4 },
            if k % 30 < 15 { 0.3 } else { -0.2 },
        );
        let ego = chassis.step(action);
        let yaw_accel = (ego.yaw_rate - before.yaw_rate) / 0.1;
        assert!((ego.yaw_accel - yaw_accel).abs() < 1e-9);
        // a_x = dv_x/dt − v_y·ω over the step, to the accuracy of the substep average.
        let ax_fd = (ego.vx - before.vx) / 0.1
            - 0.5 * (before.vy * before.yaw_rate + ego.vy * ego.yaw_rate);
        assert!(
            (ego.ax - ax_fd).abs() < 0.05 + 0.05 * ax_fd.abs(),
            "step {k}: ax {} vs {}",
            ego.ax,
            ax_fd
        );
    }
}

#[test]
fn bad_actions_are_errors() {
    for (acc, steer, component) in [
        (f64::NAN, 0.0, "a_acc"),
        (0.0, f64::INFINITY, "a_steer"),
        (1.5, 0.0, "a_acc"),
        (0.0, -1.0001, "a_steer"),
    ] {
        let err = Action::new(acc, steer).unwrap_err();
        assert_eq!(err.component, component);
        assert!(err.to_string().contains(component));
    }
    assert!(Action::new(-1.0, 1.0).is_ok());
    let parsed: Result<Action, _> = serde_json::from_str("[0.5, 2.0]");
    assert!(parsed.unwrap_err().to_string().contains("a_steer"));
}

/// The cross-platform fingerprint; `web/tests/determinism.rs` checks the same golden file.
const GOLDEN_FINGERPRINT: &str = include_str!("golden/chassis_model3_seed7_500.hex");

#[test]
fn random_drive_fingerprint_is_the_golden_value() {
    assert_eq!(
        dynadreamer_core::sim::fingerprint::vehicle("Model3", 7, 500).unwrap(),
        GOLDEN_FINGERPRINT.trim()
    );
    // The fingerprint is sensitive: another seed or one step more changes it.
    assert_ne!(
        dynadreamer_core::sim::fingerprint::vehicle("Model3", 8, 500).unwrap(),
        GOLDEN_FINGERPRINT.trim()
    );
    assert_ne!(
        dynadreamer_core::sim::fingerprint::vehicle("Model3", 7, 501).unwrap(),
        GOLDEN_FINGERPRINT.trim()
    );
}
