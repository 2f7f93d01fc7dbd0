//! The demo session: exported-layout weights from bytes, ticks with the real and imagined
//! frames and θ̂, and clear errors for truncated or missing weights.

use dynadreamer_core::demo::{seeded_weights, ModelCard, Models, Session};

/// Seeded smoke networks in the layout `dynadreamer export` writes.
fn exported() -> (ModelCard, Vec<u8>, Vec<u8>, Vec<u8>) {
    let card = ModelCard::smoke();
    let w = seeded_weights(&card, 1).unwrap();
    (card, w.wm, w.actor, w.egodyn.unwrap())
}

#[test]
fn a_session_ticks_with_real_and_imagined_frames_and_theta() {
    let (card, wm, actor, ego) = exported();
    let side = card.wm.tokenizer.image;
    let models = Models::from_bytes(card, &wm, Some(&actor), Some(&ego)).unwrap();
    let mut session = Session::new(models, "urban", "Microlino", 3, 4).unwrap();
    let mut ticks = 0;
    for _ in 0..20 {
        let t = session.tick().unwrap();
        ticks += 1;
        assert_eq!(t.bev.len(), side * side * 3);
        assert_eq!(t.imagined.len(), 4);
        assert!(t.imagined.iter().all(|f| f.len() == side * side * 3));
        // Imagined frames are decoded images, not blank buffers.
        assert!(t.imagined[0].iter().any(|&p| p != t.imagined[0][0]));
        let theta = t.theta_hat.expect("θ̂ with ego-dynamics weights");
        assert!(theta.iter().all(|v| v.is_finite() && *v > 0.0), "{theta:?}");
        assert_eq!(t.vehicle, "Microlino");
        if t.end.is_some() {
            assert!(session.tick().is_err(), "an ended episode does not tick");
            break;
        }
    }
    assert!(ticks > 0);
}

#[test]
fn bad_weights_are_errors_that_say_what_is_wrong() {
    let (card, wm, actor, ego) = exported();
    let err = Models::from_bytes(card.clone(), &wm[..wm.len() / 2], Some(&actor), Some(&ego))
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("world-model") && err.contains("truncated"),
        "{err}"
    );
    let err = Models::from_bytes(card.clone(), &wm, Some(&actor), None)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("ego-dynamics"), "{err}");
    // Actor weights from another network: a missing tensor is named.
    let err = Models::from_bytes(card.clone(), &wm, Some(&ego), Some(&ego))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("actor."), "{err}");
    // Without actor weights the expert drives.
    let models = Models::from_bytes(card, &wm, None, Some(&ego)).unwrap();
    let mut session = Session::new(models, "highway", "Fusorosa", 1, 2).unwrap();
    let t = session.tick().unwrap();
    assert_eq!(t.imagined.len(), 2);
    assert!(Session::new(
        Models::from_bytes(exported().0, &wm, None, Some(&ego)).unwrap(),
        "mars",
        "Fusorosa",
        1,
        2
    )
    .is_err());
}

/// Decoding elsewhere (the page's decoder workers) gives the very frames the session decodes
/// inline: same seed, same latents, same pixels.
#[test]
fn frame_decoder_matches_inline_decoding() {
    use dynadreamer_core::demo::FrameDecoder;
    let (card, wm, actor, ego) = exported();
    let decoder = FrameDecoder::from_bytes(&card, &wm).unwrap();
    let session = |inline: bool| {
        let models = Models::from_bytes(card.clone(), &wm, Some(&actor), Some(&ego)).unwrap();
        let mut s = Session::new(models, "urban", "Fusorosa", 5, 3).unwrap();
        s.decode_inline = inline;
        s
    };
    let (mut inline, mut elsewhere) = (session(true), session(false));
    for _ in 0..6 {
        let a = inline.tick().unwrap();
        let b = elsewhere.tick().unwrap();
        assert!(b.imagined.is_empty() && a.imagined_latents.is_empty());
        assert_eq!(a.bev, b.bev);
        assert_eq!(a.action, b.action);
        assert_eq!(b.imagined_latents.len(), 3 * card.wm.tokenizer.latent());
        assert_eq!(decoder.decode(&b.imagined_latents).unwrap(), a.imagined);
        if a.end.is_some() {
            break;
        }
    }
    let err = decoder.decode(&[0.5; 7]).err().unwrap().to_string();
    assert!(err.contains("latents"), "{err}");
}

/// With the expert at the wheel, a session drives exactly the expert's episode (the same
/// actions as the expert alone on the same seed and vehicle), while the identifier and the
/// world model still run; the agent is refused when there is no actor.
#[test]
fn the_expert_can_drive_a_session() {
    use dynadreamer_core::demo::DriverChoice;
    use dynadreamer_core::sim::env::{
        DrivingEnv, EnvConfig, ResetOptions, Scenario, VehicleChoice,
    };
    use dynadreamer_core::sim::expert::Expert;
    let (card, wm, actor, ego) = exported();
    let side = card.wm.tokenizer.image;
    let models = Models::from_bytes(card.clone(), &wm, Some(&actor), Some(&ego)).unwrap();
    let mut session = Session::new(models, "urban", "Fusorosa", 7, 2).unwrap();
    assert_eq!(session.driver(), DriverChoice::Agent);
    session.set_driver(DriverChoice::Expert).unwrap();
    let mut env = DrivingEnv::new(EnvConfig::new(Scenario::Urban).with_bev_size(side)).unwrap();
    let options = ResetOptions {
        vehicle: VehicleChoice::parse("Fusorosa").unwrap(),
        randomise: true,
    };
    env.reset(7, &options).unwrap();
    let mut expert = Expert::new();
    for step in 0..60 {
        let t = session.tick().unwrap();
        let a = expert.act(&mut env);
        let alone = [a.acc() as f32, a.steer() as f32];
        assert_eq!(t.action, alone, "step {step}");
        assert_eq!(t.imagined.len(), 2);
        assert!(t.theta_hat.is_some());
        let s = env.step(alone.map(f64::from)).unwrap();
        assert_eq!(t.end, s.info.end, "step {step}");
        if t.end.is_some() {
            break;
        }
    }
    assert!(DriverChoice::parse("autopilot").is_err());
    let no_actor = Models::from_bytes(card, &wm, None, Some(&ego)).unwrap();
    let mut session = Session::new(no_actor, "urban", "Microlino", 1, 2).unwrap();
    assert_eq!(session.driver(), DriverChoice::Expert);
    let refused = session
        .set_driver(DriverChoice::Agent)
        .unwrap_err()
        .to_string();
    assert!(refused.contains("no actor"), "{refused}");
}

/// An episode replays from its recording: the `given` driver feeding the recorded actions
/// drives the same world (same frames, same fingerprint); a given driver needs an action each
/// tick, a bad action is refused without moving anything, and actions are only taken from
/// the caller when the `given` driver drives.
#[test]
fn a_recorded_episode_replays_to_the_same_world() {
    use dynadreamer_core::demo::{DriverChoice, EpisodeStart};
    let (card, wm, actor, ego) = exported();
    let models = || Models::from_bytes(card.clone(), &wm, Some(&actor), Some(&ego)).unwrap();
    let mut driven = Session::new(models(), "urban", "Microlino", 9, 2).unwrap();
    let mut frames = Vec::new();
    for _ in 0..25 {
        let t = driven.tick().unwrap();
        frames.push(t.bev);
        if t.end.is_some() {
            break;
        }
    }
    let recording = driven.recording();
    assert_eq!(recording.actions.len(), frames.len());
    assert_eq!(recording.fingerprint, driven.fingerprint());
    assert_eq!(
        recording.start,
        EpisodeStart::new("urban", "Microlino", 9, 2)
    );

    let mut replay = Session::start(models(), recording.start.clone()).unwrap();
    replay.set_driver(DriverChoice::Given).unwrap();
    let missing = replay.tick().unwrap_err().to_string();
    assert!(missing.contains("needs its action"), "{missing}");
    for bad in [[f32::NAN, 0.0], [0.0, 1.5]] {
        let err = replay.tick_with(Some(bad)).unwrap_err().to_string();
        assert!(err.contains("action"), "{err}");
    }
    for (i, action) in recording.actions.iter().enumerate() {
        let t = replay.tick_with(Some(*action)).unwrap();
        assert_eq!(t.bev, frames[i], "step {i}");
        assert_eq!(t.action, *action);
    }
    assert_eq!(replay.fingerprint(), recording.fingerprint);
    // Another action sequence is another world.
    let mut other = Session::start(models(), recording.start.clone()).unwrap();
    other.set_driver(DriverChoice::Given).unwrap();
    other.tick_with(Some([1.0, 0.3])).unwrap();
    assert_ne!(other.fingerprint(), driven.recording().fingerprint);
    let mut agent = Session::new(models(), "urban", "Microlino", 9, 2).unwrap();
    let err = agent.tick_with(Some([0.0, 0.0])).unwrap_err().to_string();
    assert!(err.contains("agent drives"), "{err}");
}

/// A custom ground-truth chassis (the editor's) is driven as it is: θ* is the spec's own,
/// without the paper's randomisation; a bad spec is refused with its field's name.
#[test]
fn a_custom_chassis_starts_an_episode_with_its_own_theta() {
    use dynadreamer_core::demo::chassis::ChassisEdit;
    use dynadreamer_core::demo::EpisodeStart;
    use dynadreamer_core::sim::fleet::{self, VehicleInstance};
    let (card, wm, actor, ego) = exported();
    let models = || Models::from_bytes(card.clone(), &wm, Some(&actor), Some(&ego)).unwrap();
    let base = fleet::vehicle("Microlino").unwrap();
    let heavier = ChassisEdit {
        mass: 1.5 * base.mass,
        ..ChassisEdit::of(&base)
    }
    .apply(&base)
    .unwrap();
    let start = EpisodeStart {
        spec: Some(heavier.clone()),
        ..EpisodeStart::new("urban", "Microlino", 4, 2)
    };
    let mut session = Session::start(models(), start.clone()).unwrap();
    let t = session.tick().unwrap();
    let expected = VehicleInstance::nominal(&heavier).theta().to_array();
    for (got, want) in t.theta_true.iter().zip(expected) {
        assert!(
            (f64::from(*got) - want).abs() <= 1e-4 * want,
            "{got} {want}"
        );
    }
    assert_eq!(t.vehicle, heavier.name);
    let mut broken = heavier;
    broken.mass = -1.0;
    let err = Session::start(
        models(),
        EpisodeStart {
            spec: Some(broken),
            ..start
        },
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("`mass`"), "{err}");
}

/// Inline decoding scores imagination: no figure on the first tick, then one per look-ahead
/// that has a strip behind it, every one a finite PSNR.
#[test]
fn inline_ticks_score_their_imagination() {
    let (card, wm, actor, ego) = exported();
    let models = Models::from_bytes(card, &wm, Some(&actor), Some(&ego)).unwrap();
    let mut session = Session::new(models, "highway", "Fusorosa", 2, 3).unwrap();
    let first = session.tick().unwrap().imagination.unwrap();
    assert_eq!(first.psnr_by_lookahead, vec![None, None, None]);
    let mut scored = 0;
    for tick in 1..5 {
        let t = session.tick().unwrap();
        let readout = t.imagination.unwrap();
        let available = readout.psnr_by_lookahead.iter().flatten().count();
        assert_eq!(available, tick.min(3), "tick {tick}");
        assert!(readout
            .psnr_by_lookahead
            .iter()
            .flatten()
            .all(|db| db.is_finite() && *db > 0.0));
        scored += available;
        assert_eq!(readout.frames_scored, scored);
        if t.end.is_some() {
            break;
        }
    }
}
