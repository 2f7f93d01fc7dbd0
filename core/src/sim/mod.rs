//! The driving simulator that replaces CarDreamer + CARLA (DESIGN.md §3).

pub mod chassis;
pub mod fleet;
pub mod maneuver;

pub use chassis::{Action, ActionError, Chassis, ChassisState, EgoState};
pub use fleet::{Category, Randomisation, SpecError, Split, Theta, VehicleInstance, VehicleSpec};
