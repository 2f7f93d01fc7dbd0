//! The replay (`replay::Dataset`): files that round-trip and refuse damage, a capacity that
//! drops whole episodes, privileged rows that stay aligned with their steps, and checkpoints
//! taken before the first episode closes.

use candle_core::Device;
use dynadreamer_core::egodyn::data::{collect, Exploration};
use dynadreamer_core::replay::Dataset;
use dynadreamer_core::sim::env::VehicleChoice;
use dynadreamer_core::sim::fleet::{self, VehicleInstance};
use dynadreamer_core::sim::task::EndEvent;

#[test]
fn a_replay_round_trips_through_its_file_and_a_truncated_file_is_an_error() {
    let data = collect(
        &VehicleChoice::TrainPool,
        6,
        3,
        Exploration::default(),
        None,
        2,
        |_| {},
    )
    .unwrap();
    let bytes = data.to_safetensors().unwrap();
    let back = Dataset::from_safetensors(&bytes).unwrap();
    assert_eq!(back, data);
    let err = Dataset::from_safetensors(&bytes[..bytes.len() / 2]).unwrap_err();
    assert!(err.to_string().contains("driving data"), "{err}");
    // The same data is the same bytes: the metadata's two keys (vehicles, scenarios) came out
    // in a hash map's order, different from one map to the next, before the header was sorted.
    for _ in 0..20 {
        assert!(data.to_safetensors().unwrap() == bytes);
    }
    assert!(back.to_safetensors().unwrap() == bytes);
}

/// A training run's first checkpoint can come before its first episode ends: the file then
/// holds no episode and must read back as an empty replay (it once failed with "0 episodes but
/// … 1 vehicle names", so that such a run could not resume).
#[test]
fn a_replay_with_no_closed_episode_round_trips_as_empty() {
    let mut data = Dataset::with_frames(2);
    let empty = Dataset::from_safetensors(&data.to_safetensors().unwrap()).unwrap();
    assert_eq!(empty, data);
    data.record_step([1.0; 6], [0.1, 0.2], 0.5, &[7; 12]);
    data.record_step([2.0; 6], [0.3, 0.4], 0.5, &[8; 12]);
    let back = Dataset::from_safetensors(&data.to_safetensors().unwrap()).unwrap();
    assert!(back.is_empty() && back.episodes.is_empty(), "{back:?}");
    assert_eq!(back.frame_size, 2);
    // One closed episode after it: the step in progress is still left out.
    let theta = VehicleInstance::nominal(&fleet::vehicle("Model3").unwrap()).theta();
    data.end_episode(
        [3.0; 6],
        &[9; 12],
        EndEvent::Arrival,
        &theta,
        "Model3",
        "urban",
    );
    data.record_step([4.0; 6], [0.0, 0.0], 0.0, &[1; 12]);
    let back = Dataset::from_safetensors(&data.to_safetensors().unwrap()).unwrap();
    assert_eq!(back.len(), 3);
    assert_eq!(back.episodes.len(), 1);
    assert_eq!(back.episodes[0].vehicle, "Model3");
    assert!(back.episodes[0].terminated);
}

#[test]
fn replay_trim_drops_the_oldest_episodes_and_keeps_the_index() {
    let mut data = collect(
        &VehicleChoice::TrainPool,
        3,
        21,
        Exploration::default(),
        Some(64),
        2,
        |_| {},
    )
    .unwrap();
    let lens: Vec<usize> = data.episodes.iter().map(|e| e.len).collect();
    let third = data.episodes[2].clone();
    let frame = 64 * 64 * 3;
    let last_frame = data.frames[(third.start) * frame..(third.start + 1) * frame].to_vec();
    data.trim(lens[2] + lens[1] - 1);
    // Two episodes no longer fit: only the last one remains, moved to the front.
    assert_eq!(data.episodes.len(), 1);
    assert_eq!(data.len(), lens[2]);
    assert_eq!(data.episodes[0].start, 0);
    assert_eq!(data.episodes[0].theta, third.theta);
    assert_eq!(data.frames.len(), lens[2] * frame);
    assert_eq!(&data.frames[..frame], &last_frame[..]);
    assert_eq!(data.episode(lens[2] - 1).len, lens[2]);
    // A capacity above the size drops nothing.
    data.trim(1_000_000);
    assert_eq!(data.episodes.len(), 1);
}

#[test]
fn privileged_rows_stay_aligned_with_the_steps_through_trim_append_and_files() {
    let theta = VehicleInstance::nominal(&fleet::vehicle("Model3").unwrap()).theta();
    // Episodes of 3, 4 and 5 states; row k of the privileged state is [k, k + 0.5, 0, …] and
    // its clearance k / 1000.
    let record = |data: &mut Dataset, labelled: bool, offset: usize| {
        let mut k = offset;
        for len in [3usize, 4, 5] {
            for _ in 0..len - 1 {
                data.record_step([k as f32; 6], [0.1, 0.2], 1.0, &[]);
                if labelled {
                    data.record_privileged(std::array::from_fn(|j| k as f32 + 0.5 * j as f32));
                    data.record_clearance(k as f32 / 1000.0);
                }
                k += 1;
            }
            data.end_episode(
                [k as f32; 6],
                &[],
                EndEvent::OutOfLane,
                &theta,
                "Model3",
                "urban",
            );
            if labelled {
                data.record_privileged(std::array::from_fn(|j| k as f32 + 0.5 * j as f32));
                data.record_clearance(k as f32 / 1000.0);
            }
            k += 1;
        }
    };
    let mut data = Dataset::with_frames(0);
    record(&mut data, true, 0);
    assert!(data.has_privileged());
    assert_eq!(data.privileged.len(), 12);
    // Dropping the first episode drops its rows: step 0 is now state 3, row 3.
    data.trim(10);
    assert_eq!(data.len(), 9);
    assert_eq!(data.states[0][0], 3.0);
    assert_eq!(data.privileged[0][0], 3.0);
    assert_eq!(data.privileged[8][1], 11.5);
    assert!(data.has_clearance());
    assert_eq!((data.clearance[0], data.clearance[8]), (0.003, 0.011));
    let mut more = Dataset::with_frames(0);
    record(&mut more, true, 100);
    data.append(more);
    assert!(data.has_privileged());
    assert_eq!(data.privileged[9][0], 100.0);
    assert_eq!(data.clearance[9], 0.1);
    let back = Dataset::from_safetensors(&data.to_safetensors().unwrap()).unwrap();
    assert_eq!(back.privileged, data.privileged);
    assert_eq!(back.clearance, data.clearance);
    assert!(back.has_privileged() && back.has_clearance());
    // A replay begun without the rows (an older checkpoint) stays without, never misaligned.
    let mut old = Dataset::with_frames(0);
    record(&mut old, false, 0);
    record(&mut old, true, 50);
    assert!(old.privileged.is_empty() && !old.has_privileged());
    assert!(old.clearance.is_empty() && !old.has_clearance());
    let old_back = Dataset::from_safetensors(&old.to_safetensors().unwrap()).unwrap();
    assert!(old_back.privileged.is_empty() && old_back.clearance.is_empty());
    let mut labelled = Dataset::with_frames(0);
    record(&mut labelled, true, 200);
    old.append(labelled);
    assert!(old.privileged.is_empty() && !old.has_privileged());
    // A file whose rows do not match its steps is refused, naming the tensor.
    let bytes = data.to_safetensors().unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    for name in ["privileged", "clearance"] {
        let mut tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).unwrap();
        let short = tensors[name].narrow(0, 0, 5).unwrap();
        tensors.insert(name.into(), short);
        let broken = safetensors::serialize(tensors.iter(), meta.metadata().clone()).unwrap();
        let err = Dataset::from_safetensors(&broken)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains(&format!("`{name}`")), "{err}");
    }
}
