//! `dynadreamer._native`: the simulator of `dynadreamer-core` (`core::sim`) for Python. One
//! [`Simulator`] is one `DrivingEnv` plus the privileged expert and the episode's trajectory
//! hash; `dynadreamer.envs` wraps it as a `gymnasium.Env`. Every Rust error becomes a Python
//! `ValueError` carrying the Rust message, and nothing here panics on any input: actions, seeds,
//! vehicle names and specs are all checked by `core` before they reach the world.

use dynadreamer_core::metrics::driving::{Condition, DrivingTally};
use dynadreamer_core::sim::env::{
    DrivingEnv, EnvConfig, Info, ResetOptions, Scenario, Step, VehicleChoice,
};
use dynadreamer_core::sim::expert::Expert;
use dynadreamer_core::sim::fingerprint::hash_step;
use dynadreamer_core::sim::privileged::{privileged_features, FEATURES};
use dynadreamer_core::sim::task::RewardTerms;
use dynadreamer_core::sim::theta::Theta;
use dynadreamer_core::sim::VehicleSpec;
use dynadreamer_core::util::TrajectoryHash;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyDict, PyList};

/// What `step` returns to Python: (BEV bytes, reward, terminated, truncated, info).
type StepResult<'py> = (Bound<'py, PyByteArray>, f64, bool, bool, Bound<'py, PyDict>);

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// One driving world: reset with a seed and a vehicle, step with [throttle/brake, steer] in
/// [-1, 1]², read the BEV as H × W × 3 RGB bytes.
#[pyclass(module = "dynadreamer._native")]
struct Simulator {
    env: DrivingEnv,
    expert: Expert,
    hash: TrajectoryHash,
    running: bool,
    /// θ* of the episode by name, built once at reset and shared by every step's info.
    theta: Option<Py<PyDict>>,
    /// The evaluation protocol's counts over the steps since `begin_tally`, and how the last
    /// counted episode ended.
    tally: Option<DrivingTally>,
    last_end: Option<String>,
}

#[pymethods]
impl Simulator {
    /// `scenario`: "urban" or "highway"; `bev_size`: 64 or 128 px.
    #[new]
    fn new(scenario: &str, bev_size: usize) -> PyResult<Self> {
        let scenario = Scenario::parse(scenario).map_err(value_error)?;
        let config = EnvConfig::new(scenario).with_bev_size(bev_size);
        Ok(Self {
            env: DrivingEnv::new(config).map_err(value_error)?,
            expert: Expert::new(),
            hash: TrajectoryHash::new(),
            running: false,
            theta: None,
            tally: None,
            last_end: None,
        })
    }

    /// Starts the episode of `seed` with `vehicle` (a fleet name, "train-pool", "zero-shot",
    /// "scaled-pool") or `spec_json` (a vehicle spec, the fields of `dynadreamer fleet --json`),
    /// randomised by the nine-factor chassis randomisation when `randomise`. Returns the BEV
    /// bytes and the info dict.
    #[pyo3(signature = (seed, vehicle = "train-pool", spec_json = None, randomise = true))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: u64,
        vehicle: &str,
        spec_json: Option<&str>,
        randomise: bool,
    ) -> PyResult<(Bound<'py, PyByteArray>, Bound<'py, PyDict>)> {
        let vehicle = match spec_json {
            Some(json) => {
                let spec: VehicleSpec = serde_json::from_str(json)
                    .map_err(|e| value_error(format!("vehicle spec: {e}")))?;
                spec.validate().map_err(value_error)?;
                VehicleChoice::Custom(Box::new(spec))
            }
            None => VehicleChoice::parse(vehicle).map_err(value_error)?,
        };
        let options = ResetOptions { vehicle, randomise };
        let (obs, info) = self.env.reset(seed, &options).map_err(value_error)?;
        self.expert = Expert::new();
        self.hash = TrajectoryHash::new();
        self.running = true;
        let theta = named(py, &Theta::NAMES, &info.theta.to_array())?;
        self.theta = Some(theta.clone().unbind());
        Ok((
            PyByteArray::new(py, &obs.bev),
            info_dict(py, &info, &theta)?,
        ))
    }

    /// One env step with `action` = [throttle/brake, steer]: (BEV bytes, reward, terminated,
    /// truncated, info). A non-finite or out-of-range action, or a step outside an episode,
    /// raises `ValueError` and leaves the world as it was.
    fn step<'py>(&mut self, py: Python<'py>, action: Vec<f64>) -> PyResult<StepResult<'py>> {
        let action: [f64; 2] = action.as_slice().try_into().map_err(|_| {
            value_error(format!(
                "action must hold 2 numbers (throttle/brake, steer), got {}",
                action.len()
            ))
        })?;
        let step = self.env.step(action).map_err(value_error)?;
        self.record(py, step)
    }

    /// The privileged expert's action for the current state, [throttle/brake, steer] (it reads
    /// the route, the traffic and the exact chassis). Driving with it reproduces
    /// `dynadreamer rollout --policy expert`.
    fn expert_action(&mut self) -> PyResult<[f64; 2]> {
        if !self.running {
            return Err(value_error(
                "expert_action() needs a running episode; call reset()",
            ));
        }
        let action = self.expert.act(&mut self.env);
        Ok([action.acc(), action.steer()])
    }

    /// The privileged state (`core::sim::privileged`): lateral deviation / 2.5 m, heading
    /// error (rad), speed / v_des, yaw rate (rad/s), route curvature × 10 m at 10, 20 and 30 m
    /// ahead, road-wheel angle / δ_max.
    fn route_features(&self) -> PyResult<[f32; FEATURES]> {
        privileged_features(&self.env).ok_or_else(|| value_error("route_features() needs reset()"))
    }

    /// The hex hash of this episode's steps, the one `dynadreamer rollout` prints for the
    /// same seed, vehicle and actions.
    fn trajectory_hash(&self) -> String {
        self.hash.hex()
    }

    /// A fleet vehicle's spec as JSON, the shape `reset`'s `spec_json` reads.
    #[staticmethod]
    fn spec_json(name: &str) -> PyResult<String> {
        let spec = dynadreamer_core::sim::fleet::vehicle(name).map_err(value_error)?;
        serde_json::to_string(&spec).map_err(value_error)
    }

    /// Starts counting the evaluation protocol's driving figures (`core::metrics::driving`, the
    /// counts of `dynadreamer eval`) over every step from here, with rates as shares of
    /// `episodes`.
    fn begin_tally(&mut self, episodes: usize) -> PyResult<()> {
        if episodes == 0 {
            return Err(value_error("a tally needs at least one episode"));
        }
        self.tally = Some(DrivingTally::new(episodes));
        self.last_end = None;
        Ok(())
    }

    /// (episodes ended since `begin_tally`, the last one's end as `dynadreamer eval` logs it).
    fn tally_progress(&self) -> PyResult<(usize, Option<String>)> {
        let tally = self
            .tally
            .as_ref()
            .ok_or_else(|| value_error("no tally begun"))?;
        Ok((tally.ended(), self.last_end.clone()))
    }

    /// The counted figures as JSON, one condition of `eval.json` (the model figures null).
    fn tally_json(&self) -> PyResult<String> {
        let tally = self
            .tally
            .as_ref()
            .ok_or_else(|| value_error("no tally begun"))?;
        serde_json::to_string(&tally.clone().finish()).map_err(value_error)
    }

    /// The vehicle choice and randomisation of the protocol's condition `name` (S1, S2, S3), as
    /// `reset` takes them.
    #[staticmethod]
    fn condition_vehicle(name: &str) -> PyResult<(String, bool)> {
        let options = Condition::parse(name).map_err(value_error)?.reset_options();
        let vehicle = match options.vehicle {
            VehicleChoice::TrainPool => "train-pool".to_string(),
            VehicleChoice::Named(name) => name,
            other => return Err(value_error(format!("condition {name} drives {other:?}"))),
        };
        Ok((vehicle, options.randomise))
    }

    /// The fleet's vehicle names.
    #[staticmethod]
    fn vehicles() -> Vec<String> {
        dynadreamer_core::sim::fleet::fleet()
            .into_iter()
            .map(|v| v.name)
            .collect()
    }
}

impl Simulator {
    fn record<'py>(&mut self, py: Python<'py>, step: Step) -> PyResult<StepResult<'py>> {
        hash_step(&mut self.hash, &step);
        if let Some(tally) = &mut self.tally {
            if let Some(end) = tally.record(&self.env, &step) {
                self.last_end = Some(end.to_string());
            }
        }
        if step.terminated || step.truncated {
            self.running = false;
        }
        let theta = match &self.theta {
            // A copy: Gymnasium asks for new info data on every call.
            Some(theta) => theta.bind(py).copy()?,
            None => named(py, &Theta::NAMES, &step.info.theta.to_array())?,
        };
        let info = info_dict(py, &step.info, &theta)?;
        Ok((
            PyByteArray::new(py, &step.obs.bev),
            step.reward,
            step.terminated,
            step.truncated,
            info,
        ))
    }
}

fn named<'py>(py: Python<'py>, names: &[&str], values: &[f64]) -> PyResult<Bound<'py, PyDict>> {
    let dict = PyDict::new(py);
    for (name, value) in names.iter().zip(values) {
        dict.set_item(*name, *value)?;
    }
    Ok(dict)
}

/// The step's information as Python values: the reward terms by name, the end event, θ*, the
/// ego state x_t and the tracking figures.
fn info_dict<'py>(
    py: Python<'py>,
    info: &Info,
    theta: &Bound<'py, PyDict>,
) -> PyResult<Bound<'py, PyDict>> {
    let dict = PyDict::new(py);
    let t = &info.reward_terms;
    let terms = [
        t.speed,
        t.lateral,
        t.heading,
        t.waypoint,
        t.stability,
        t.collision,
        t.destination,
    ];
    dict.set_item("step", info.step)?;
    dict.set_item("vehicle", &info.vehicle)?;
    dict.set_item("reward_terms", named(py, &RewardTerms::NAMES, &terms)?)?;
    dict.set_item("end", info.end.map(|e| format!("{e:?}").to_lowercase()))?;
    dict.set_item("theta", theta)?;
    dict.set_item("ego_state", PyList::new(py, info.ego.to_array())?)?;
    dict.set_item("lateral_deviation", info.lateral_deviation)?;
    dict.set_item("heading_error", info.heading_error)?;
    dict.set_item("speed", info.speed)?;
    dict.set_item("jerk", info.jerk)?;
    dict.set_item("progress", info.progress)?;
    dict.set_item("position", PyList::new(py, info.position)?)?;
    dict.set_item("yaw", info.yaw)?;
    Ok(dict)
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Simulator>()?;
    m.add(
        "STATE_NAMES",
        ["vx", "vy", "ax", "ay", "yaw_rate", "yaw_accel"],
    )?;
    m.add("REWARD_TERMS", RewardTerms::NAMES)?;
    m.add("THETA_NAMES", Theta::NAMES)?;
    m.add("ROUTE_FEATURES", FEATURES)?;
    Ok(())
}
