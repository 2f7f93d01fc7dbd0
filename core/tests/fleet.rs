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

#[test]
fn a_scaled_vehicle_keeps_its_ratios_and_changes_its_size() {
    let tt = fleet::vehicle("TT").unwrap();
    let small = tt.scaled(0.6);
    small.validate().unwrap();
    // Field by field: lengths × s; mass, area and power × s²; I_z × s⁴; nothing else moves.
    let (s, area) = (0.6, 0.36);
    let mut tire = tt.tire;
    tire.relaxation_length *= s;
    let expected = VehicleSpec {
        name: "TT*0.60".into(),
        length: tt.length * s,
        width: tt.width * s,
        wheelbase: tt.wheelbase * s,
        lf: tt.lf * s,
        lr: tt.lr * s,
        mass: tt.mass * area,
        iz: tt.iz * area * area,
        cg_height: tt.cg_height * s,
        track_front: tt.track_front * s,
        track_rear: tt.track_rear * s,
        tire,
        drive_power: tt.drive_power * area,
        frontal_area: tt.frontal_area * area,
        ..tt.clone()
    };
    assert_eq!(small, expected);
    let (a, b) = (
        VehicleInstance::nominal(&tt).theta(),
        VehicleInstance::nominal(&small).theta(),
    );
    let close =
        |x: f64, y: f64, what: &str| assert!((x / y - 1.0).abs() < 1e-9, "{what}: {x} vs {y}");
    // What the motion pins stays the vehicle's own: C/m and I_z/(m·lf·lr); C·l/I_z grows as 1/s.
    close(b.cf / b.m, a.cf / a.m, "cf/m");
    close(b.cr / b.m, a.cr / a.m, "cr/m");
    close(
        b.iz / (b.m * b.lf * b.lr),
        a.iz / (a.m * a.lf * a.lr),
        "dynamic index",
    );
    close(b.lf * b.cf / b.iz, a.lf * a.cf / a.iz / s, "lf*cf/iz");
    close(b.delta_max, a.delta_max, "delta_max");
}

#[test]
fn the_scaled_pool_reaches_the_microlinos_size_and_keeps_half_the_pool_as_it_is() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let pool: Vec<String> = fleet::training_pool().into_iter().map(|v| v.name).collect();
    let microlino = VehicleInstance::nominal(&fleet::vehicle("Microlino").unwrap()).theta();
    let (mut unscaled, mut below, mut scales) = (0, [0usize; 3], Vec::new());
    let mut bases = std::collections::BTreeSet::new();
    let draws = 4000;
    for _ in 0..draws {
        let spec = fleet::scaled_pool_vehicle(&mut rng);
        spec.validate().unwrap();
        assert_eq!(spec.split, Split::Train);
        if pool.contains(&spec.name) {
            unscaled += 1;
            bases.insert(spec.name);
            continue;
        }
        let (base, named) = spec.name.split_once('*').expect("a scaled name");
        assert!(pool.iter().any(|n| n == base), "{base}");
        bases.insert(base.to_string());
        let original = fleet::vehicle(base).unwrap();
        let scale = spec.wheelbase / original.wheelbase;
        assert!(
            (scale - named.parse::<f64>().unwrap()).abs() <= 0.005,
            "{}",
            spec.name
        );
        let (lo, hi) = fleet::SCALE_RANGE;
        assert!((lo..=hi).contains(&scale), "{scale}");
        scales.push(scale);
        let t = VehicleInstance::nominal(&spec).theta();
        for (k, (x, micro)) in [
            (t.m, microlino.m),
            (t.iz, microlino.iz),
            (t.cf, microlino.cf),
        ]
        .into_iter()
        .enumerate()
        {
            below[k] += usize::from(x < micro);
        }
    }
    assert_eq!(bases.len(), pool.len(), "every training vehicle is drawn");
    let share = unscaled as f64 / draws as f64;
    assert!(
        (share - fleet::UNSCALED_SHARE).abs() < 0.03,
        "unscaled share {share}"
    );
    // Log-uniform: the median scale is the range's geometric mean, √(0.6·1.15) = 0.83.
    scales.sort_by(f64::total_cmp);
    let median = scales[scales.len() / 2];
    assert!((median - 0.8307).abs() < 0.02, "median scale {median}");
    // The paper's pool has no vehicle below the Microlino's m, I_z or C_f; the scaled one does.
    for (k, n) in below.iter().enumerate() {
        assert!(
            *n > draws / 50,
            "parameter {k}: {n} of {draws} draws below the Microlino"
        );
    }
}

/// A spec as `dynadreamer fleet --json` prints it (with its derived θ* and understeer
/// gradient) reads back as the same spec; `from_text` tells JSON from TOML; unknown JSON keys
/// and bad values are named.
#[test]
fn a_fleet_json_entry_reads_back_as_its_spec() {
    let spec = fleet::vehicle("Microlino").unwrap();
    let mut entry = serde_json::to_value(&spec).unwrap();
    let object = entry.as_object_mut().unwrap();
    object.insert("theta".into(), serde_json::json!({"m": 1.0}));
    object.insert("understeer_deg_per_g".into(), serde_json::json!(2.5));
    let text = serde_json::to_string_pretty(&entry).unwrap();
    assert_eq!(VehicleSpec::from_json(&text).unwrap(), spec);
    assert_eq!(
        VehicleSpec::from_text(&format!("\n  {text}")).unwrap(),
        spec
    );
    assert_eq!(VehicleSpec::from_text(&spec.to_toml()).unwrap(), spec);
    let turbo = text.replacen("{", "{\"turbo\": true,", 1);
    let err = VehicleSpec::from_text(&turbo).unwrap_err().to_string();
    assert!(err.contains("turbo") && err.contains("JSON"), "{err}");
    let light = serde_json::to_string(&serde_json::json!({"mass": -1.0})).unwrap();
    assert!(VehicleSpec::from_text(&light).is_err());
    let mut negative = serde_json::to_value(&spec).unwrap();
    negative["mass"] = serde_json::json!(-2.0);
    let err = VehicleSpec::from_json(&negative.to_string())
        .unwrap_err()
        .to_string();
    assert!(err.contains("`mass`"), "{err}");
}
