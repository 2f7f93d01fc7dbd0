//! Traffic models, reward terms, routes, the environment API and its determinism
//! (issue: driving world).

use dynadreamer_core::sim::env::{
    DrivingEnv, EnvConfig, EnvError, ResetOptions, Scenario, VehicleChoice,
};
use dynadreamer_core::sim::expert::Expert;
use dynadreamer_core::sim::idm::{idm_accel, mobil_accepts};
use dynadreamer_core::sim::junction::TrafficIndex;
use dynadreamer_core::sim::maps;
use dynadreamer_core::sim::task::{reward, RewardConfig, RewardInput, Route};
use dynadreamer_core::sim::traffic::{EgoView, Npc, Traffic, TrafficConfig};
use dynadreamer_core::util::TrajectoryHash;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

#[test]
fn idm_follows_its_formula() {
    // a = 3·[1 − (10/20)^4 − (s*/30)²], s* = 5 + 10·1.5 + 10·2/(2·√15).
    let s_star = 5.0 + 15.0 + 20.0 / (2.0 * 15f64.sqrt());
    let expected = 3.0 * (1.0 - 0.0625 - (s_star / 30.0) * (s_star / 30.0));
    assert!((idm_accel(10.0, 20.0, Some((30.0, 8.0))) - expected).abs() < 1e-12);
    assert!(idm_accel(20.0, 20.0, None).abs() < 1e-12);
    assert!((idm_accel(0.0, 20.0, None) - 3.0).abs() < 1e-12);
    // Closing fast on a near leader brakes hard; a far, faster leader is free road.
    assert!(idm_accel(15.0, 20.0, Some((8.0, 0.0))) < -9.0);
    assert!(
        (idm_accel(10.0, 20.0, Some((500.0, 20.0))) - idm_accel(10.0, 20.0, None)).abs() < 0.01
    );
}

#[test]
fn mobil_rule_thresholds() {
    assert!(mobil_accepts(0.0, 0.3, 0.0, 0.0));
    assert!(!mobil_accepts(0.0, 0.15, 0.0, 0.0), "gain below 0.2 m/s²");
    assert!(
        !mobil_accepts(0.0, 2.0, -2.5, 0.0),
        "new follower would brake harder than 2 m/s²"
    );
    assert!(mobil_accepts(0.0, 2.0, -1.9, 0.0));
}

/// NPC `a` on the middle lane of the highway's long straight behind a slow NPC; optionally a
/// fast NPC close behind in both neighbouring lanes.
fn overtaking_scene(blockers: bool) -> (Traffic, usize) {
    let map = maps::highway();
    let index = TrafficIndex::new(&map);
    let middle = (0..map.lanes.len())
        .find(|&l| {
            map.lanes[l].left.is_some()
                && map.lanes[l].right.is_some()
                && map.lanes[l].length() > 300.0
        })
        .unwrap();
    let (left, right) = (
        map.lanes[middle].left.unwrap(),
        map.lanes[middle].right.unwrap(),
    );
    let npc = |lane: usize, s: f64, speed: f64| Npc {
        lane,
        s,
        lateral: 0.0,
        speed,
        accel: 0.0,
        length: 4.5,
        width: 1.9,
        speed_factor: 1.0,
        plan: map.lanes[lane].successors.iter().take(1).copied().collect(),
        granted: false,
        waiting_since: None,
        leaving: None,
        next_decision: 0.0,
    };
    let mut npcs = vec![npc(middle, 100.0, 20.0), npc(middle, 125.0, 5.0)];
    if blockers {
        npcs.push(npc(left, 92.0, 25.0));
        npcs.push(npc(right, 92.0, 25.0));
    }
    let mut t = Traffic::new(
        TrafficConfig {
            vehicles: npcs.len(),
            ..TrafficConfig::default()
        },
        0,
    );
    t.npcs = npcs;
    let c = map.lanes[middle].center(100.0);
    let ghost = EgoView::ghost(c.pos, c.heading);
    for _ in 0..15 {
        t.step(&map, &index, &ghost, &[]);
    }
    (t, middle)
}

#[test]
fn mobil_overtakes_a_slow_leader_only_when_safe() {
    let (free, middle) = overtaking_scene(false);
    assert_ne!(
        free.npcs[0].lane, middle,
        "free neighbours: the blocked vehicle changes lane"
    );
    let (blocked, middle) = overtaking_scene(true);
    assert_eq!(
        blocked.npcs[0].lane, middle,
        "a fast follower close behind forbids the change"
    );
}

#[test]
fn reward_terms_match_hand_computed_values() {
    let c = RewardConfig::paper(10.0);
    let still = reward(&c, &RewardInput::default());
    assert_eq!(
        still.total(),
        0.0,
        "a stationary vehicle earns no dense reward"
    );

    let x = RewardInput {
        v_parallel: 5.0,
        lateral_deviation: 1.5,
        heading_error: std::f64::consts::FRAC_PI_3,
        waypoints_completed: 2,
        ..Default::default()
    };
    let r = reward(&c, &x);
    assert!((r.speed - 1.0).abs() < 1e-12);
    assert!((r.lateral - 0.5 * (-1.0f64).exp()).abs() < 1e-12);
    assert!((r.heading - 0.5 * 0.5 * 0.5).abs() < 1e-12);
    assert_eq!(r.waypoint, 2.0);

    let fast = reward(
        &c,
        &RewardInput {
            v_parallel: 15.0,
            v_perpendicular: 3.0,
            ..Default::default()
        },
    );
    assert!((fast.speed - (2.0 - 2.0 * 0.5 - 0.5)).abs() < 1e-12);
    let backwards = reward(
        &c,
        &RewardInput {
            v_parallel: 5.0,
            heading_error: std::f64::consts::PI,
            ..Default::default()
        },
    );
    assert!((backwards.heading + 0.5).abs() < 1e-12);

    let calm = reward(
        &c,
        &RewardInput {
            lateral_accel: 1.4,
            yaw_accel: -7.9,
            ..Default::default()
        },
    );
    assert_eq!(calm.stability, 0.0, "inside both dead zones");
    let rough = reward(
        &c,
        &RewardInput {
            lateral_accel: -2.5,
            yaw_accel: 10.0,
            ..Default::default()
        },
    );
    assert!((rough.stability + 0.02 * (1.0 + 0.05 * 2.0)).abs() < 1e-12);

    assert_eq!(
        reward(
            &c,
            &RewardInput {
                collision: true,
                speed: 0.5,
                ..Default::default()
            }
        )
        .collision,
        -30.0
    );
    assert_eq!(
        reward(
            &c,
            &RewardInput {
                collision: true,
                speed: 10.0,
                ..Default::default()
            }
        )
        .collision,
        -300.0
    );
    assert_eq!(
        reward(
            &c,
            &RewardInput {
                goal_reached: true,
                ..Default::default()
            }
        )
        .destination,
        20.0
    );
}

#[test]
fn routes_are_connected_and_on_the_road() {
    for map in [maps::urban(), maps::highway()] {
        let index = TrafficIndex::new(&map);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for k in 0..60 {
            let (lane, s, _) = index.spawn_points[(k * 37) % index.spawn_points.len()];
            let route = Route::random(&map, &mut rng, lane, s, 0.5);
            assert!(
                (150.0..=402.0).contains(&route.length),
                "{} route {k}: {} m",
                map.name,
                route.length
            );
            for pair in route.waypoints.windows(2) {
                let gap = (pair[1].pos - pair[0].pos).length();
                assert!(
                    gap < 1.3,
                    "{} route {k}: waypoints {gap:.2} m apart",
                    map.name
                );
            }
            for pair in route.lanes.windows(2) {
                let a = &map.lanes[pair[0]];
                let linked = a.successors.contains(&pair[1])
                    || a.left == Some(pair[1])
                    || a.right == Some(pair[1]);
                assert!(
                    linked,
                    "{} route {k}: {} does not lead to {}",
                    map.name, pair[0], pair[1]
                );
            }
            assert!(
                route.waypoints.iter().all(|w| map.on_road(w.pos)),
                "{} route {k} leaves the road",
                map.name
            );
        }
    }
}

fn expert_episode(env: &mut DrivingEnv, seed: u64, options: &ResetOptions) -> (String, u32) {
    env.reset(seed, options).unwrap();
    let mut expert = Expert::new();
    let mut hash = TrajectoryHash::new();
    loop {
        let action = expert.act(env);
        let step = env.step_action(action).unwrap();
        dynadreamer_core::sim::fingerprint::hash_step(&mut hash, &step);
        if step.terminated || step.truncated {
            return (hash.hex(), step.info.step);
        }
    }
}

#[test]
fn same_seed_same_episode() {
    let mut env = DrivingEnv::new(EnvConfig::new(Scenario::Urban)).unwrap();
    let options = ResetOptions::default();
    let first = expert_episode(&mut env, 3, &options);
    let again = expert_episode(&mut env, 3, &options);
    let other = expert_episode(&mut env, 4, &options);
    assert_eq!(first, again);
    assert_ne!(first.0, other.0);
}

/// The world fingerprint; `web/tests/determinism.rs` checks the same golden file in wasm.
const GOLDEN_WORLD: &str = include_str!("golden/world_urban_seed11_500.hex");

#[test]
fn world_fingerprint_is_the_golden_value() {
    let hash = dynadreamer_core::sim::fingerprint::world(Scenario::Urban, 11, 500).unwrap();
    assert_eq!(hash, GOLDEN_WORLD.trim());
    let longer = dynadreamer_core::sim::fingerprint::world(Scenario::Urban, 11, 501).unwrap();
    assert_ne!(longer, hash);
}

/// The same run rendered, every frame's pixels hashed too, at both BEV sizes;
/// `web/tests/determinism.rs` checks the same golden files in wasm.
const GOLDEN_BEV_128: &str = include_str!("golden/bev_urban_seed11_200_128.hex");
const GOLDEN_BEV_64: &str = include_str!("golden/bev_urban_seed11_200_64.hex");

#[test]
fn rendered_fingerprints_are_the_golden_values() {
    use dynadreamer_core::sim::fingerprint::world_frames;
    let at = |size| world_frames(Scenario::Urban, 11, 200, Some(size)).unwrap();
    let (large, small) = (at(128), at(64));
    assert_eq!(large, GOLDEN_BEV_128.trim(), "128 px frames");
    assert_eq!(small, GOLDEN_BEV_64.trim(), "64 px frames");
    let unrendered = world_frames(Scenario::Urban, 11, 200, None).unwrap();
    assert_ne!(large, unrendered);
}

#[test]
fn snapshot_restore_replays_exactly() {
    let mut env = DrivingEnv::new(EnvConfig::new(Scenario::Highway)).unwrap();
    env.reset(2, &ResetOptions::default()).unwrap();
    for _ in 0..30 {
        env.step([0.3, 0.0]).unwrap();
    }
    let snapshot = env.snapshot().unwrap();
    let run = |env: &mut DrivingEnv| {
        let mut hash = TrajectoryHash::new();
        for k in 0..40 {
            let step = env
                .step([0.2, if k % 10 < 5 { 0.02 } else { -0.02 }])
                .unwrap();
            dynadreamer_core::sim::fingerprint::hash_step(&mut hash, &step);
            hash.bytes(&step.obs.bev);
        }
        hash.hex()
    };
    let first = run(&mut env);
    env.restore(snapshot);
    assert_eq!(run(&mut env), first);
}

#[test]
fn bad_input_is_a_clear_error_and_changes_nothing() {
    let mut env = DrivingEnv::new(EnvConfig::new(Scenario::Urban)).unwrap();
    assert!(matches!(env.step([0.0, 0.0]), Err(EnvError::NotRunning)));
    env.reset(1, &ResetOptions::default()).unwrap();
    env.step([0.5, 0.0]).unwrap();
    let before = env.snapshot().unwrap();
    for action in [[f64::NAN, 0.0], [0.0, 1.5], [f64::INFINITY, 0.0]] {
        let err = env.step(action).unwrap_err().to_string();
        assert!(err.contains("a_acc") || err.contains("a_steer"), "{err}");
    }
    let after = env.snapshot().unwrap();
    assert_eq!(before.step, after.step);
    assert_eq!(before.chassis_state, after.chassis_state);
    let err = VehicleChoice::parse("Batmobile").unwrap_err().to_string();
    assert!(err.contains("Batmobile"), "{err}");
    let mut config = EnvConfig::new(Scenario::Urban);
    config.bev_size = 100;
    let err = DrivingEnv::new(config)
        .err()
        .expect("bev_size 100 is rejected")
        .to_string();
    assert!(err.contains("bev_size 100"), "{err}");
    assert!(Scenario::parse("moon")
        .unwrap_err()
        .to_string()
        .contains("moon"));
}

#[test]
fn observation_and_info_are_complete() {
    let mut env = DrivingEnv::new(EnvConfig::new(Scenario::Urban)).unwrap();
    let options = ResetOptions {
        vehicle: VehicleChoice::parse("Microlino").unwrap(),
        randomise: true,
    };
    let (obs, info) = env.reset(9, &options).unwrap();
    assert_eq!(obs.bev.len(), 64 * 64 * 3);
    assert_eq!(info.vehicle, "Microlino");
    assert!(info.theta.m > 700.0 * 0.69 && info.theta.m < 706.0 * 1.51);
    let step = env.step([0.2, 0.0]).unwrap();
    let terms = step.info.reward_terms;
    assert!((terms.total() - step.reward).abs() < 1e-12);
    assert!(step.info.speed > 0.0 && step.info.end.is_none());
    // The ego is drawn red at the centre of the frame.
    let (col, row) = (32, 40);
    assert_eq!(&step.obs.bev[(row * 64 + col) * 3..][..3], &[230, 30, 30]);
}

#[test]
fn background_traffic_does_not_crash_into_itself() {
    for map in [maps::urban(), maps::highway()] {
        let index = TrafficIndex::new(&map);
        let c = map.lanes[map.spawn_lanes[3]].center(10.0);
        let ghost = EgoView::ghost(c.pos, c.heading);
        let mut t = Traffic::new(TrafficConfig::default(), 7);
        t.populate(&map, &index, &ghost);
        let steps = 20_000;
        let mut moving = 0.0;
        for _ in 0..steps {
            t.step(&map, &index, &ghost, &[]);
            moving += t.npcs.iter().filter(|n| n.speed > 0.5).count() as f64;
        }
        assert_eq!(t.npcs.len(), 30, "{}: density kept", map.name);
        let rate = t.npc_collisions as f64 / (steps as f64 * 30.0);
        assert!(
            rate < 1e-4,
            "{}: {} NPC-NPC overlaps in {steps} steps",
            map.name,
            t.npc_collisions
        );
        assert!(
            moving / (steps as f64 * 30.0) > 0.7,
            "{}: traffic flows",
            map.name
        );
    }
}

#[test]
fn a_batch_steps_together_and_rejects_bad_actions_whole() {
    use dynadreamer_core::sim::env::EnvBatch;
    let mut config = EnvConfig::new(Scenario::Highway);
    config.render = false;
    let mut batch = EnvBatch::new(config, 3).unwrap();
    let starts = batch.reset(40, &ResetOptions::default()).unwrap();
    assert_eq!(starts.len(), 3);
    assert_ne!(
        starts[0].1.position, starts[1].1.position,
        "each env has its own seed"
    );
    let steps = batch.step(&[[0.2, 0.0]; 3]).unwrap();
    assert!(steps.iter().all(|s| s.info.step == 1));
    let err = batch
        .step(&[[0.2, 0.0], [f64::NAN, 0.0], [0.2, 0.0]])
        .unwrap_err();
    assert!(err.to_string().contains("a_acc"));
    // The first environment did not step either.
    assert!(batch.envs.iter().all(|e| e.world().unwrap().step == 1));
}

/// A car standing `to_line` m before the stop line of `lane`, heading into `next`.
fn waiting_car(
    map: &dynadreamer_core::sim::road::RoadMap,
    lane: usize,
    next: usize,
    to_line: f64,
) -> Npc {
    let stop = map.lanes[lane].length() - dynadreamer_core::sim::idm::STOP_LINE_SETBACK;
    Npc {
        lane,
        s: stop - to_line,
        lateral: 0.0,
        speed: 0.0,
        accel: 0.0,
        length: 4.5,
        width: 1.9,
        speed_factor: 1.0,
        plan: vec![next, map.lanes[next].successors[0]],
        granted: false,
        waiting_since: None,
        leaving: None,
        next_decision: 1e9,
    }
}

fn junction_traffic(npcs: Vec<Npc>) -> Traffic {
    let mut t = Traffic::new(
        TrafficConfig {
            vehicles: npcs.len(),
            ..TrafficConfig::default()
        },
        0,
    );
    t.npcs = npcs;
    t
}

#[test]
fn only_the_front_car_of_a_queue_is_let_into_a_junction() {
    // An approach lane with two movements A and B, and a car standing on a lane C that
    // conflicts with A but not with B: A is refused, B is free.
    let map = maps::urban();
    let index = TrafficIndex::new(&map);
    let conflicts = |a: usize| {
        index.conflicts[a]
            .iter()
            .map(|c| c.lane)
            .collect::<Vec<_>>()
    };
    let car_conflicts = |a: usize| {
        index.conflicts[a]
            .iter()
            .filter(|c| c.clear_car.is_some_and(|clear| clear > 5.0))
            .map(|c| c.lane)
            .collect::<Vec<_>>()
    };
    let (lane, a, b, c) = (0..map.lanes.len())
        .filter(|&l| map.lanes[l].junction.is_none())
        .flat_map(|l| {
            let succ = map.lanes[l].successors.clone();
            let pairs: Vec<(usize, usize)> = succ
                .iter()
                .flat_map(|&a| succ.iter().map(move |&b| (a, b)))
                .filter(|(a, b)| a != b)
                .collect();
            pairs.into_iter().map(move |(a, b)| (l, a, b))
        })
        .filter(|&(_, a, _)| map.lanes[a].junction.is_some())
        .find_map(|(l, a, b)| {
            let free_for_b = conflicts(b);
            car_conflicts(a)
                .into_iter()
                .find(|c| !free_for_b.contains(c) && map.lanes[*c].predecessors.len() == 1)
                .map(|c| (l, a, b, c))
        })
        .expect("the urban map has an approach with a blocked and a free movement");
    let ghost = EgoView::ghost(map.lanes[lane].center(0.0).pos, 0.0);
    let mut blocker = waiting_car(&map, lane, a, 0.0);
    blocker.lane = c;
    blocker.s = 0.5;
    blocker.plan = map.lanes[c].successors.clone();
    blocker.granted = true;
    let leader = waiting_car(&map, lane, a, 0.0);
    let follower = waiting_car(&map, lane, b, 5.0);

    // The follower alone at that distance is let into B...
    let mut alone = junction_traffic(vec![blocker.clone(), follower.clone()]);
    alone.step(&map, &index, &ghost, &[]);
    alone.step(&map, &index, &ghost, &[]);
    assert!(alone.npcs[1].granted, "B is free: the car is admitted");

    // ...but behind a leader that waits for A it does not ask: a grant held from behind the
    // leader would block the traffic the leader waits for.
    let mut queue = junction_traffic(vec![blocker, leader, follower]);
    for _ in 0..5 {
        queue.step(&map, &index, &ghost, &[]);
        if queue.npcs[1].lane == lane {
            assert!(!queue.npcs[1].granted, "A is blocked by the car on C");
            assert!(
                !queue.npcs[2].granted,
                "the follower asked from behind its leader"
            );
        }
    }
}

#[test]
fn a_waiting_ego_at_its_line_does_not_hold_back_the_traffic_it_waits_for() {
    // A car without right of way at the end of its approach, and a priority movement C
    // across its path that the ego is about to take from 4.9 m before its line, standing.
    let map = maps::urban();
    let index = TrafficIndex::new(&map);
    let (lane, a, c) = (0..map.lanes.len())
        .filter(|&a| map.lanes[a].junction.is_some() && !map.lanes[a].priority)
        .find_map(|a| {
            let lane = map.lanes[a].predecessors[0];
            index.conflicts[a]
                .iter()
                .find(|c| map.lanes[c.lane].priority && c.clear_car.is_some())
                .map(|c| (lane, a, c.lane))
        })
        .expect("the urban map has a minor movement crossing a priority one");
    let ghost = EgoView::ghost(map.lanes[lane].center(0.0).pos, 0.0);
    let admitted = |ego_waits: bool| {
        let mut t = junction_traffic(vec![waiting_car(&map, lane, a, 0.0)]);
        t.ego_intent = Some((c, 4.9, 0.0));
        t.ego_waiting = ego_waits.then_some((c, 0.0));
        t.step(&map, &index, &ghost, &[]);
        t.npcs[0].granted || t.npcs[0].lane != lane
    };
    assert!(
        !admitted(false),
        "an ego about to go with right of way is given way"
    );
    assert!(
        admitted(true),
        "an ego that is itself refused is ordered by who waited longer, not given way"
    );
}

#[test]
fn the_scaled_pool_drives_scaled_vehicles_deterministically() {
    let mut env = DrivingEnv::new(EnvConfig::new(Scenario::Urban)).unwrap();
    let options = ResetOptions {
        vehicle: VehicleChoice::parse("scaled-pool").unwrap(),
        randomise: true,
    };
    assert_eq!(
        VehicleChoice::pool("scaled-pool"),
        Some(VehicleChoice::ScaledPool)
    );
    assert_eq!(VehicleChoice::pool("Microlino"), None);
    let mut scaled_seeds = Vec::new();
    for seed in 0..12 {
        let (_, info) = env.reset(seed, &options).unwrap();
        let vehicle = env.chassis().unwrap().vehicle();
        if let Some((base, _)) = info.vehicle.split_once('*') {
            // The chassis simulates the scaled body, not the table's.
            let original = dynadreamer_core::sim::fleet::vehicle(base).unwrap();
            let s = vehicle.base.wheelbase / original.wheelbase;
            assert!((0.6..=1.15).contains(&s), "{}", info.vehicle);
            assert!((vehicle.base.length / original.length - s).abs() < 1e-12);
            assert!((vehicle.base.mass / original.mass - s * s).abs() < 1e-12);
            scaled_seeds.push(seed);
        }
    }
    assert!(
        (3..=9).contains(&scaled_seeds.len()),
        "{scaled_seeds:?} of 12 scaled"
    );
    // The expert drives a scaled vehicle, the same way twice.
    let seed = scaled_seeds[0];
    let first = expert_episode(&mut env, seed, &options);
    assert_eq!(first, expert_episode(&mut env, seed, &options));
    let (_, info) = env.reset(seed, &options).unwrap();
    assert!(info.vehicle.contains('*'));
    assert!(
        first.1 > 20,
        "the expert drove {} {} steps",
        info.vehicle,
        first.1
    );
}

/// The expert's advice (`Expert::advise`, DAgger's labels) is its action, and leaves the
/// traffic's record of the ego's junction grant as the driver left it: an expert that drives
/// takes grants at junctions, an adviser whose advice is followed takes none.
#[test]
fn expert_advice_leaves_the_traffic_alone() {
    let options = ResetOptions::default();
    let grants = |advise: bool| {
        let mut env = DrivingEnv::new(EnvConfig::new(Scenario::Urban)).unwrap();
        env.reset(3, &options).unwrap();
        let mut expert = Expert::new();
        let mut granted_steps = 0;
        let mut first_action = None;
        loop {
            let action = if advise {
                expert.advise(&mut env)
            } else {
                expert.act(&mut env)
            };
            first_action.get_or_insert(action);
            granted_steps += usize::from(env.world().unwrap().traffic.ego_grant.is_some());
            let step = env.step_action(action).unwrap();
            if step.terminated || step.truncated {
                return (granted_steps, step.info.step, first_action.unwrap());
            }
        }
    };
    let (driving, steps, first) = grants(false);
    let (advising, _, first_advice) = grants(true);
    assert!(
        driving > 0,
        "the expert holds a grant on {driving} of {steps} steps"
    );
    assert_eq!(advising, 0);
    assert_eq!(first_advice, first, "the same action from the same state");
}
