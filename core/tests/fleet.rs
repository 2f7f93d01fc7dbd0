//! The fleet table, randomisation and θ* (issue: foundation).

use dynadreamer_core::sim::fleet::{self, Randomisation, Split, VehicleInstance, VehicleSpec};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

#[test]
fn every_built_in_spec_is_valid_and_matches_its_table_row() {
    for spec in fleet::fleet() {
        spec.validate().unwrap();
        let t = VehicleInstance::nominal(&spec).theta();
        assert!((t.lf + t.lr - spec.wheelbase).abs() < 1e-12);
        assert!(
            (t.iz - spec.mass * spec.lf * spec.lr).abs() < 1e-6,
            "{}: Iz = m·lf·lr",
            spec.name
        );
        // C = k·Fz_axle at static load (DESIGN.md §3).
        let fz_front = spec.mass * fleet::GRAVITY * spec.lr / spec.wheelbase;
        assert!(
            (t.cf - spec.k_front * fz_front).abs() < 1e-6 * t.cf,
            "{}",
            spec.name
        );
        assert!(
            t.cf / fz_front < t.cr / (spec.mass * fleet::GRAVITY - fz_front),
            "{} must understeer",
            spec.name
        );
    }
    let coupe = VehicleInstance::nominal(&fleet::vehicle("coupe").unwrap()).theta();
    assert!((coupe.cf / 1000.0 - 118.3).abs() < 0.1 && (coupe.cr / 1000.0 - 149.3).abs() < 0.1);
}

#[test]
fn randomisation_factors_stay_in_their_ranges() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (lo, hi) = Randomisation::FACTOR_RANGE;
    let (mut min, mut max) = (f64::MAX, f64::MIN);
    for _ in 0..5000 {
        let r = Randomisation::sample(&mut rng);
        for f in [
            r.mass,
            r.drag,
            r.friction,
            r.damping,
            r.steer_max,
            r.lat_stiffness,
            r.long_stiffness,
        ] {
            assert!((lo..hi).contains(&f), "{r:?}");
            min = min.min(f);
            max = max.max(f);
        }
        assert!(r.com_dx.abs() <= 0.15 && r.com_dz.abs() <= 0.05, "{r:?}");
    }
    // The draws cover the range rather than a corner of it.
    assert!(min < 0.71 && max > 1.49, "min {min} max {max}");
}

#[test]
fn theta_moves_with_the_randomisation() {
    let spec = fleet::vehicle("Sprinter").unwrap();
    let base = VehicleInstance::nominal(&spec).theta();
    let heavy = VehicleInstance::new(
        &spec,
        Randomisation {
            mass: 1.3,
            ..Randomisation::NONE
        },
    )
    .theta();
    assert!((heavy.m / base.m - 1.3).abs() < 1e-12 && (heavy.iz / base.iz - 1.3).abs() < 1e-12);
    assert_eq!(
        (heavy.lf, heavy.lr, heavy.delta_max),
        (base.lf, base.lr, base.delta_max)
    );
    // Stiffness grows with load, but less than proportionally (load sensitivity).
    assert!(heavy.cf > base.cf && heavy.cf < 1.3 * base.cf);

    let forward = VehicleInstance::new(
        &spec,
        Randomisation {
            com_dx: 0.1,
            ..Randomisation::NONE
        },
    )
    .theta();
    assert!(
        (forward.lf - (base.lf - 0.1)).abs() < 1e-12
            && (forward.lr - (base.lr + 0.1)).abs() < 1e-12
    );
    assert!((forward.lf + forward.lr - spec.wheelbase).abs() < 1e-12);
    // CoM forward: more load, hence more stiffness, on the front axle.
    assert!(forward.cf > base.cf && forward.cr < base.cr);

    let r = Randomisation {
        steer_max: 0.8,
        lat_stiffness: 1.2,
        ..Randomisation::NONE
    };
    let t = VehicleInstance::new(&spec, r).theta();
    assert!((t.delta_max / base.delta_max - 0.8).abs() < 1e-12);
    assert!((t.cf / base.cf - 1.2).abs() < 1e-12 && (t.cr / base.cr - 1.2).abs() < 1e-12);
}

#[test]
fn training_pool_and_zero_shot_pair() {
    let pool = fleet::training_pool();
    assert_eq!(pool.len(), 17);
    assert!(pool.iter().all(|v| v.split == Split::Train));
    let pair: Vec<String> = fleet::zero_shot_pair()
        .into_iter()
        .map(|v| v.name)
        .collect();
    assert_eq!(pair, ["Fusorosa", "Microlino"]);
}

fn valid_toml() -> String {
    fleet::vehicle("T2").unwrap().to_toml()
}

#[test]
fn a_custom_spec_round_trips_through_toml() {
    let text = valid_toml().replace("name = \"T2\"", "name = \"Custom\"");
    let spec = VehicleSpec::from_toml(&text).unwrap();
    assert_eq!(spec.name, "Custom");
    assert_eq!(spec.mass, 1105.0);
}

#[test]
fn invalid_specs_are_rejected_naming_the_field() {
    let cases = [
        (
            valid_toml().replace("mass = 1105.0", "mass = -3.0"),
            "`mass`",
        ),
        (valid_toml().replace("lf = 1.39", "lf = 1.5"), "`lf`"),
        (
            valid_toml().replace("mass = 1105.0", "mass = 1105.0\nturbo = true"),
            "turbo",
        ),
        (valid_toml().replace("mu = 0.9", "mu = 0.0"), "`tire.mu`"),
        (
            valid_toml().replace("drive_front_share = 0.0", "drive_front_share = 2.0"),
            "`drive_front_share`",
        ),
    ];
    for (text, field) in cases {
        let err = VehicleSpec::from_toml(&text).unwrap_err().to_string();
        assert!(err.contains(field), "expected {field} in: {err}");
    }
    let err = fleet::vehicle("Batmobile").unwrap_err().to_string();
    assert!(
        err.contains("Batmobile") && err.contains("Microlino"),
        "{err}"
    );
}
