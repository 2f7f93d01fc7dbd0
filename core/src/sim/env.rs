//! `DrivingEnv`: the Gymnasium-like API over the simulator (DESIGN.md §3 "API"):
//! `reset(seed, options) -> (obs, info)` and `step(action) -> Step { obs, reward, terminated,
//! truncated, info }`, a typed `Info`, `snapshot()` / `restore()` of the whole world, and
//! [`EnvBatch`] for stepping several environments together. Same seed, same trajectory, bit
//! for bit, natively and in wasm.

use std::sync::Arc;

use glam::DVec2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::bev::{BevRenderer, WorldBox};
use super::chassis::{Action, ActionError, Chassis, EgoState};
use super::fleet::{self, SpecError, Theta, VehicleInstance, VehicleSpec};
use super::junction::TrafficIndex;
use super::maps;
use super::road::{MapError, RoadMap};
use super::task::{reward, EndEvent, RewardConfig, RewardInput, RewardTerms, Route, RouteState};
use super::traffic::{self, EgoView, Traffic, TrafficConfig};

/// The paper's two scenarios.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Scenario {
    Urban,
    Highway,
}

impl Scenario {
    pub fn parse(name: &str) -> Result<Self, MapError> {
        match name {
            "urban" => Ok(Scenario::Urban),
            "highway" => Ok(Scenario::Highway),
            other => Err(MapError::Map(format!(
                "unknown scenario `{other}`; choose urban or highway"
            ))),
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Scenario::Urban => "urban",
            Scenario::Highway => "highway",
        }
    }

    /// Target speed v_des of the reward (m/s).
    pub fn target_speed(&self) -> f64 {
        match self {
            Scenario::Urban => 11.0,
            Scenario::Highway => 18.0,
        }
    }

    /// Chance per long stretch that a route changes lane.
    fn lane_change_chance(&self) -> f64 {
        match self {
            Scenario::Urban => 0.15,
            Scenario::Highway => 0.5,
        }
    }
}

/// Which vehicle an episode drives.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VehicleChoice {
    /// One fleet vehicle by name.
    Named(String),
    /// A random vehicle of the 17-variant training pool, per episode.
    TrainPool,
    /// Fusorosa or Microlino, per episode.
    ZeroShot,
    /// A training-pool vehicle, per episode, at its size or geometrically scaled
    /// ([`fleet::scaled_pool_vehicle`]): the identifier's wider chassis pool.
    ScaledPool,
    /// A custom vehicle.
    Custom(Box<VehicleSpec>),
}

impl VehicleChoice {
    /// `train-pool`, `zero-shot`, `scaled-pool`, or a fleet vehicle's name.
    pub fn parse(name: &str) -> Result<Self, SpecError> {
        Ok(match name {
            "train-pool" => VehicleChoice::TrainPool,
            "zero-shot" => VehicleChoice::ZeroShot,
            "scaled-pool" => VehicleChoice::ScaledPool,
            other => VehicleChoice::Named(fleet::vehicle(other)?.name),
        })
    }

    /// A pool of training vehicles by name: `train-pool` or `scaled-pool`; `None` otherwise.
    pub fn pool(name: &str) -> Option<Self> {
        match name {
            "train-pool" => Some(VehicleChoice::TrainPool),
            "scaled-pool" => Some(VehicleChoice::ScaledPool),
            _ => None,
        }
    }
}

/// Options of one episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResetOptions {
    pub vehicle: VehicleChoice,
    /// Apply the nine-factor chassis randomisation.
    pub randomise: bool,
}

impl Default for ResetOptions {
    fn default() -> Self {
        Self {
            vehicle: VehicleChoice::TrainPool,
            randomise: true,
        }
    }
}

/// Environment configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvConfig {
    pub scenario: Scenario,
    /// BEV side in pixels (64 or 128).
    pub bev_size: usize,
    /// Render the BEV (off for dynamics-only data collection and benchmarks).
    pub render: bool,
    pub traffic: TrafficConfig,
    pub reward: RewardConfig,
    pub max_steps: u32,
    /// Cross-track deviation (m) past which the episode ends out of lane.
    pub max_lateral_deviation: f64,
}

impl EnvConfig {
    pub fn new(scenario: Scenario) -> Self {
        Self {
            scenario,
            bev_size: 64,
            render: true,
            traffic: TrafficConfig::default(),
            reward: RewardConfig::paper(scenario.target_speed()),
            max_steps: 500,
            max_lateral_deviation: 2.5,
        }
    }

    /// The same config rendering `size` × `size` BEV frames.
    pub fn with_bev_size(mut self, size: usize) -> Self {
        self.render = true;
        self.bev_size = size;
        self
    }
}

/// Error from the environment API.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EnvError {
    #[error(transparent)]
    Action(#[from] ActionError),
    #[error(transparent)]
    Spec(#[from] SpecError),
    #[error(transparent)]
    Map(#[from] MapError),
    #[error("bev_size {0} is not supported: use 64 or 128")]
    BevSize(usize),
    #[error("step() called before reset() or after the episode ended; call reset()")]
    NotRunning,
}

/// What the agent sees.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// RGB u8, bev_size × bev_size × 3, heading up (empty when rendering is off).
    pub bev: Vec<u8>,
    /// Ego state x_t = [vx, vy, ax, ay, ω, ω̇].
    pub ego: [f64; 6],
}

/// Typed step information.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Info {
    pub step: u32,
    pub ego: EgoState,
    pub theta: Theta,
    pub vehicle: String,
    pub reward_terms: RewardTerms,
    pub end: Option<EndEvent>,
    pub lateral_deviation: f64,
    pub heading_error: f64,
    pub speed: f64,
    /// Longitudinal and lateral jerk magnitude (m/s³).
    pub jerk: f64,
    /// Share of the route completed.
    pub progress: f64,
    pub position: [f64; 2],
    pub yaw: f64,
}

/// Result of one step.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    pub obs: Observation,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub info: Info,
}

/// A map with everything derived from it, shared between environments.
#[derive(Debug)]
pub struct MapAssets {
    pub map: RoadMap,
    pub index: TrafficIndex,
    renderers: [BevRenderer; 2],
}

impl MapAssets {
    pub fn new(map: RoadMap) -> Self {
        let index = TrafficIndex::new(&map);
        let renderers = [BevRenderer::new(&map, 64), BevRenderer::new(&map, 128)];
        Self {
            map,
            index,
            renderers,
        }
    }

    pub fn for_scenario(scenario: Scenario) -> Arc<Self> {
        Arc::new(Self::new(
            maps::by_name(scenario.name()).expect("built-in maps exist"),
        ))
    }

    pub fn renderer(&self, size: usize) -> Result<&BevRenderer, EnvError> {
        self.renderers
            .iter()
            .find(|r| r.size == size)
            .ok_or(EnvError::BevSize(size))
    }
}

/// The whole dynamic world: plain data, cloned by `snapshot()`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct WorldState {
    pub chassis_state: super::chassis::ChassisState,
    pub vehicle: VehicleInstance,
    pub traffic: Traffic,
    pub route: Route,
    pub route_state: RouteState,
    pub step: u32,
    pub ended: bool,
    pub previous_accel: [f64; 2],
}

/// The driving environment.
pub struct DrivingEnv {
    pub config: EnvConfig,
    assets: Arc<MapAssets>,
    chassis: Option<Chassis>,
    world: Option<WorldState>,
}

impl DrivingEnv {
    pub fn new(config: EnvConfig) -> Result<Self, EnvError> {
        let assets = MapAssets::for_scenario(config.scenario);
        Self::with_assets(config, assets)
    }

    /// An environment on already-built map assets (batches share one copy).
    pub fn with_assets(config: EnvConfig, assets: Arc<MapAssets>) -> Result<Self, EnvError> {
        assets.renderer(config.bev_size)?;
        Ok(Self {
            config,
            assets,
            chassis: None,
            world: None,
        })
    }

    pub fn assets(&self) -> &Arc<MapAssets> {
        &self.assets
    }

    pub fn map(&self) -> &RoadMap {
        &self.assets.map
    }

    pub fn world(&self) -> Option<&WorldState> {
        self.world.as_ref()
    }

    pub fn chassis(&self) -> Option<&Chassis> {
        self.chassis.as_ref()
    }

    /// Starts an episode: picks the vehicle, a spawn, a route and the traffic from `seed`.
    pub fn reset(
        &mut self,
        seed: u64,
        options: &ResetOptions,
    ) -> Result<(Observation, Info), EnvError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let spec = match &options.vehicle {
            VehicleChoice::Named(name) => fleet::vehicle(name)?,
            VehicleChoice::Custom(spec) => {
                spec.validate()?;
                spec.as_ref().clone()
            }
            VehicleChoice::TrainPool => {
                let pool = fleet::training_pool();
                pool[rng.random_range(0..pool.len() as u32) as usize].clone()
            }
            VehicleChoice::ZeroShot => {
                let pair = fleet::zero_shot_pair();
                pair[rng.random_range(0..pair.len() as u32) as usize].clone()
            }
            VehicleChoice::ScaledPool => fleet::scaled_pool_vehicle(&mut rng),
        };
        let vehicle = if options.randomise {
            VehicleInstance::randomised(&spec, &mut rng)
        } else {
            VehicleInstance::nominal(&spec)
        };
        let map = &self.assets.map;
        let spawns = &self.assets.index.spawn_points;
        let (lane, s, _) = spawns[rng.random_range(0..spawns.len() as u32) as usize];
        let route = Route::random(
            map,
            &mut rng,
            lane,
            s,
            self.config.scenario.lane_change_chance(),
        );
        let start = route.waypoints[0];
        let speed = 0.8 * map.lanes[lane].speed_limit.min(self.config.reward.v_des);
        let chassis = Chassis::new(
            vehicle.clone(),
            start.pos.x,
            start.pos.y,
            start.heading,
            speed,
        );
        let mut traffic = Traffic::new(self.config.traffic.clone(), rng.random());
        let ego = ego_view(&chassis);
        traffic.populate(map, &self.assets.index, &ego);
        let route_state = route.track(
            0,
            start.pos,
            start.heading,
            DVec2::new(speed, 0.0).rotate(crate::util::unit(start.heading)),
        );
        self.world = Some(WorldState {
            chassis_state: chassis.state,
            vehicle,
            traffic,
            route,
            route_state,
            step: 0,
            ended: false,
            previous_accel: [0.0, 0.0],
        });
        self.chassis = Some(chassis);
        let obs = self.observe()?;
        let info = self.info(RewardTerms::default(), None, 0.0);
        Ok((obs, info))
    }

    fn observe(&self) -> Result<Observation, EnvError> {
        let (chassis, world) = (
            self.chassis.as_ref().ok_or(EnvError::NotRunning)?,
            self.world.as_ref().ok_or(EnvError::NotRunning)?,
        );
        let mut bev = Vec::new();
        if self.config.render {
            let renderer = self.assets.renderer(self.config.bev_size)?;
            // 1.6 m chords over the 32 m the view can show ahead: curves stay smooth at 0.25 m/px.
            let route = world.route.polyline(world.route_state.index, 21, 2);
            let others = world.traffic.boxes(&self.assets.map);
            renderer.render(&ego_box(chassis), &route, &others, &mut bev);
        }
        Ok(Observation {
            bev,
            ego: chassis.ego().to_array(),
        })
    }

    fn info(&self, reward_terms: RewardTerms, end: Option<EndEvent>, jerk: f64) -> Info {
        let chassis = self.chassis.as_ref().expect("info after reset");
        let world = self.world.as_ref().expect("info after reset");
        let ego = chassis.ego();
        Info {
            step: world.step,
            ego,
            theta: world.vehicle.theta(),
            vehicle: world.vehicle.base.name.clone(),
            reward_terms,
            end,
            lateral_deviation: world.route_state.lateral_deviation,
            heading_error: world.route_state.heading_error,
            speed: ego.speed(),
            jerk,
            progress: world.route_state.index as f64 / world.route.waypoints.len().max(1) as f64,
            position: [chassis.state.x, chassis.state.y],
            yaw: chassis.state.yaw,
        }
    }

    /// Advances the world by 0.1 s with `action`. A rejected action changes nothing.
    pub fn step(&mut self, action: [f64; 2]) -> Result<Step, EnvError> {
        let action = Action::new(action[0], action[1])?;
        self.step_action(action)
    }

    /// As [`DrivingEnv::step`] with an already validated action.
    pub fn step_action(&mut self, action: Action) -> Result<Step, EnvError> {
        let assets = Arc::clone(&self.assets);
        let map = &assets.map;
        let (Some(chassis), Some(world)) = (self.chassis.as_mut(), self.world.as_mut()) else {
            return Err(EnvError::NotRunning);
        };
        if world.ended {
            return Err(EnvError::NotRunning);
        }
        let ego = chassis.step(action);
        world.chassis_state = chassis.state;
        world.step += 1;
        let view = ego_view(chassis);
        let mut lanes = traffic::ego_lanes(map, &view.bounds);
        signal_lane_change(
            map,
            &world.route,
            world.route_state.index,
            view.bounds.center,
            &mut lanes,
        );
        world.traffic.ego_intent =
            ego_intent(map, &world.route, world.route_state.index, view.speed);
        world.traffic.step(map, &assets.index, &view, &lanes);

        let s = &chassis.state;
        let pos = DVec2::new(s.x, s.y);
        let velocity = DVec2::new(s.vx, s.vy).rotate(crate::util::unit(s.yaw));
        let previous_index = world.route_state.index;
        world.route_state = world.route.track(previous_index, pos, s.yaw, velocity);
        let rs = world.route_state;
        let last = world.route.waypoints.len() - 1;
        let goal_reached = rs.index + 3 >= last;
        let ego_bounds = view.bounds;
        let collision = world
            .traffic
            .boxes(map)
            .iter()
            .any(|b| traffic::boxes_overlap(&ego_bounds, b));
        let out_of_lane =
            rs.lateral_deviation.abs() > self.config.max_lateral_deviation || !map.on_road(pos);
        // Arrival counts only for an episode that did not end another way on the same step.
        let goal_reached = goal_reached && !collision && !out_of_lane;
        let input = RewardInput {
            v_parallel: rs.v_parallel,
            v_perpendicular: rs.v_perpendicular,
            lateral_deviation: rs.lateral_deviation,
            heading_error: rs.heading_error,
            waypoints_completed: rs.index.saturating_sub(previous_index),
            lateral_accel: ego.ay,
            yaw_accel: ego.yaw_accel,
            speed: ego.speed(),
            collision,
            goal_reached,
        };
        let terms = reward(&self.config.reward, &input);
        let end = if collision {
            Some(EndEvent::Collision)
        } else if out_of_lane {
            Some(EndEvent::OutOfLane)
        } else if goal_reached {
            Some(EndEvent::Arrival)
        } else if world.step >= self.config.max_steps {
            Some(EndEvent::Timeout)
        } else {
            None
        };
        world.ended = end.is_some();
        let accel = [ego.ax, ego.ay];
        let jerk = libm::hypot(
            accel[0] - world.previous_accel[0],
            accel[1] - world.previous_accel[1],
        ) / super::chassis::STEP_DT;
        world.previous_accel = accel;
        let obs = self.observe()?;
        let info = self.info(terms, end, jerk);
        Ok(Step {
            obs,
            reward: terms.total(),
            terminated: end.is_some_and(|e| e.terminated()),
            truncated: end == Some(EndEvent::Timeout),
            info,
        })
    }

    /// Records which junction lane the ego's driver holds a grant for (the expert calls this;
    /// traffic then keeps conflicting lanes clear for it).
    pub fn set_ego_grant(&mut self, lane: Option<super::road::LaneId>) {
        if let Some(world) = self.world.as_mut() {
            world.traffic.ego_grant = lane;
        }
    }

    /// Records the junction lane the ego's driver is waiting to enter, and since when.
    pub fn set_ego_waiting(&mut self, request: Option<(super::road::LaneId, f64)>) {
        if let Some(world) = self.world.as_mut() {
            world.traffic.ego_waiting = request;
        }
    }

    /// The whole dynamic world, for `restore`.
    pub fn snapshot(&self) -> Option<WorldState> {
        self.world.clone()
    }

    /// Puts the world back exactly as `snapshot` saw it.
    pub fn restore(&mut self, state: WorldState) {
        let mut chassis = Chassis::new(state.vehicle.clone(), 0.0, 0.0, 0.0, 0.0);
        chassis.state = state.chassis_state;
        self.chassis = Some(chassis);
        self.world = Some(state);
    }
}

/// Like a turn signal: when the route moves to a neighbour lane within the next 20 m, traffic
/// in that lane already sees the ego there.
fn signal_lane_change(
    map: &RoadMap,
    route: &Route,
    index: usize,
    pos: DVec2,
    lanes: &mut Vec<(super::road::LaneId, f64)>,
) {
    let Some(here) = route.waypoints.get(index) else {
        return;
    };
    let lane = &map.lanes[here.lane];
    let ahead = (20.0 / super::task::WAYPOINT_SPACING) as usize;
    for w in route.waypoints.iter().skip(index).take(ahead) {
        if (Some(w.lane) == lane.left || Some(w.lane) == lane.right)
            && !lanes.iter().any(|l| l.0 == w.lane)
        {
            let (s, _) = map.lanes[w.lane].local(pos);
            lanes.push((w.lane, s));
            return;
        }
    }
}

/// The next lane of the ego's route after the lane it is on, with the distance to it.
fn ego_intent(
    map: &RoadMap,
    route: &Route,
    index: usize,
    speed: f64,
) -> Option<(super::road::LaneId, f64, f64)> {
    let here = route.waypoints.get(index)?;
    let next = route.waypoints[index..]
        .iter()
        .find(|w| w.lane != here.lane)?;
    Some((next.lane, map.lanes[here.lane].length() - here.s, speed))
}

/// The ego's collision box.
pub fn ego_box(chassis: &Chassis) -> WorldBox {
    let s = &chassis.state;
    let base = &chassis.vehicle().base;
    // The box is centred on the body, not the CoM: shift by the CoM's offset from mid-wheelbase.
    let mid = 0.5 * (chassis.vehicle().lr - chassis.vehicle().lf);
    let forward = crate::util::unit(s.yaw);
    WorldBox {
        center: DVec2::new(s.x, s.y) - forward * mid,
        heading: s.yaw,
        length: base.length,
        width: base.width,
    }
}

fn ego_view(chassis: &Chassis) -> EgoView {
    EgoView {
        bounds: ego_box(chassis),
        speed: chassis.ego().speed(),
    }
}

/// Several environments stepped together (data collection and training).
pub struct EnvBatch {
    pub envs: Vec<DrivingEnv>,
}

impl EnvBatch {
    /// `count` environments sharing one copy of the map assets.
    pub fn new(config: EnvConfig, count: usize) -> Result<Self, EnvError> {
        let assets = MapAssets::for_scenario(config.scenario);
        let envs = (0..count)
            .map(|_| DrivingEnv::with_assets(config.clone(), Arc::clone(&assets)))
            .collect::<Result<_, _>>()?;
        Ok(Self { envs })
    }

    /// Resets environment k with seed `base_seed + k`.
    pub fn reset(
        &mut self,
        base_seed: u64,
        options: &ResetOptions,
    ) -> Result<Vec<(Observation, Info)>, EnvError> {
        self.envs
            .iter_mut()
            .enumerate()
            .map(|(k, env)| env.reset(base_seed + k as u64, options))
            .collect()
    }

    /// Steps every environment with its action; all actions are checked before any is used.
    pub fn step(&mut self, actions: &[[f64; 2]]) -> Result<Vec<Step>, EnvError> {
        let actions = actions
            .iter()
            .map(|a| Action::new(a[0], a[1]))
            .collect::<Result<Vec<_>, _>>()?;
        self.envs
            .iter_mut()
            .zip(actions)
            .map(|(env, a)| env.step_action(a))
            .collect()
    }
}
