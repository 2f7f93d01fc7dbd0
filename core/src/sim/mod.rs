//! The driving simulator that replaces CarDreamer + CARLA (DESIGN.md §3).

pub mod bev;
pub mod chassis;
pub mod clearance;
pub mod env;
pub mod expert;
pub mod fingerprint;
pub mod fleet;
pub mod idm;
pub mod junction;
pub mod maneuver;
pub mod maps;
pub mod privileged;
pub mod road;
pub mod task;
pub mod theta;
pub mod traffic;

pub use chassis::{Action, ActionError, Chassis, ChassisState, EgoState};
pub use fleet::{Category, Randomisation, SpecError, Split, Theta, VehicleInstance, VehicleSpec};
