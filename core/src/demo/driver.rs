//! Who drives a demo episode, and the keyboard driver's smoothing.
//!
//! A keyboard gives on/off keys, but the chassis wants a = [a_acc, a_steer] ∈ [−1, 1]² that
//! moves like a driver's hands: [`KeyboardDriver`] ramps each channel toward the held keys'
//! target at a bounded rate (units per second) and lets it return to zero when the keys are
//! released, so that a tap steers a little and a held key steers fully.

use candle_core::Result;
use serde::{Deserialize, Serialize};

use super::fail;

/// Who drives a demo episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DriverChoice {
    /// The trained actor, from the world model's state (what the paper evaluates).
    Agent,
    /// The privileged expert of `sim::expert` (route, traffic and its own limits).
    Expert,
    /// The caller gives a_t every tick (`Session::tick_with`): a person at the keyboard, a
    /// recorded episode played back, or the driving model's actions in compare mode.
    Given,
}

impl DriverChoice {
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "agent" => Ok(Self::Agent),
            "expert" => Ok(Self::Expert),
            "given" => Ok(Self::Given),
            other => fail(format!("driver `{other}` (choose agent, expert or given)")),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Agent => "agent",
            Self::Expert => "expert",
            Self::Given => "given",
        }
    }

    /// Whether weights with (or without) an actor can drive this way.
    pub fn check(self, has_actor: bool) -> Result<()> {
        if self == Self::Agent && !has_actor {
            return fail(
                "driver `agent`: these weights have no actor; only the expert can drive".into(),
            );
        }
        Ok(())
    }

    /// The agent when there are actor weights, else the expert.
    pub fn default_for(has_actor: bool) -> Self {
        if has_actor {
            Self::Agent
        } else {
            Self::Expert
        }
    }
}

/// Which driving keys are held (arrow keys or WASD on the page).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeldKeys {
    pub throttle: bool,
    pub brake: bool,
    pub left: bool,
    pub right: bool,
}

/// Keys to a smoothed action. Rates are per second of simulated time, so a replay at another
/// frame rate gives the same actions (the page steps it once per tick, `dt` = 0.1 s).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KeyboardDriver {
    /// The current [a_acc, a_steer].
    pub action: [f32; 2],
}

impl Default for KeyboardDriver {
    fn default() -> Self {
        Self::new()
    }
}

impl KeyboardDriver {
    /// a_acc per second toward full throttle (1 s from rest to full).
    pub const THROTTLE_RATE: f32 = 1.0;
    /// a_acc per second toward full braking: brakes bite faster than the drive builds.
    pub const BRAKE_RATE: f32 = 3.0;
    /// a_steer per second while a steering key is held. a_steer = 1 is about 0.47 rad of
    /// road-wheel angle at 11 m/s, so full lock takes 2 s: a tap (one tick) is 0.05.
    pub const STEER_RATE: f32 = 0.5;
    /// Per second back toward zero once keys are released (the wheel self-centres).
    pub const RELEASE_RATE: f32 = 2.0;

    pub fn new() -> Self {
        Self { action: [0.0, 0.0] }
    }

    /// The action after `dt` seconds with `keys` held. Opposite keys cancel out.
    pub fn update(&mut self, keys: HeldKeys, dt: f32) -> Result<[f32; 2]> {
        if !(dt.is_finite() && dt >= 0.0) {
            return fail(format!(
                "keyboard driver: dt must be a non-negative number of seconds, got {dt}"
            ));
        }
        let axis = |plus: bool, minus: bool| f32::from(u8::from(plus)) - f32::from(u8::from(minus));
        let acc_target = axis(keys.throttle, keys.brake);
        let acc_rate = if acc_target > 0.0 {
            Self::THROTTLE_RATE
        } else if acc_target < 0.0 {
            Self::BRAKE_RATE
        } else {
            Self::RELEASE_RATE
        };
        let steer_target = axis(keys.left, keys.right);
        let steer_rate = if steer_target == 0.0 {
            Self::RELEASE_RATE
        } else {
            Self::STEER_RATE
        };
        let approach = |value: f32, target: f32, rate: f32| {
            let step = rate * dt;
            (value + (target - value).clamp(-step, step)).clamp(-1.0, 1.0)
        };
        self.action = [
            approach(self.action[0], acc_target, acc_rate),
            approach(self.action[1], steer_target, steer_rate),
        ];
        Ok(self.action)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys(throttle: bool, brake: bool, left: bool, right: bool) -> HeldKeys {
        HeldKeys {
            throttle,
            brake,
            left,
            right,
        }
    }

    #[test]
    fn held_keys_ramp_at_their_rates_and_saturate() {
        let mut k = KeyboardDriver::new();
        let a = k.update(keys(true, false, true, false), 0.1).unwrap();
        assert!(
            (a[0] - 0.1).abs() < 1e-6 && (a[1] - 0.05).abs() < 1e-6,
            "{a:?}"
        );
        for _ in 0..40 {
            k.update(keys(true, false, true, false), 0.1).unwrap();
        }
        assert_eq!(k.action, [1.0, 1.0]);
        // Braking from full throttle: 3 per second, so −1 after 0.7 s.
        for _ in 0..7 {
            k.update(keys(false, true, false, false), 0.1).unwrap();
        }
        assert!((k.action[0] + 1.0).abs() < 1e-5, "{:?}", k.action);
        // Steering returns to the centre at 2 per second once released: at 0 after 0.5 s.
        assert!((k.action[1] - 0.0).abs() < 1e-5, "{:?}", k.action);
    }

    #[test]
    fn opposite_keys_cancel_and_bad_dt_is_refused() {
        let mut k = KeyboardDriver::new();
        k.update(keys(false, false, false, true), 0.5).unwrap();
        assert!((k.action[1] + 0.25).abs() < 1e-6, "{:?}", k.action);
        k.update(keys(true, true, true, true), 0.1).unwrap();
        assert!(
            (k.action[1] + 0.05).abs() < 1e-6,
            "released toward 0: {:?}",
            k.action
        );
        assert_eq!(k.action[0], 0.0);
        let err = k.update(HeldKeys::default(), f32::NAN).unwrap_err();
        assert!(err.to_string().contains("dt"), "{err}");
    }
}
