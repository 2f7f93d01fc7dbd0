//! The `dynadreamer` command line: every subcommand is a function here returning its
//! machine-readable result, so integration tests call the same code the binary runs.

pub mod egodyn_cmd;
pub mod fleet_cmd;
pub mod wm_cmd;
pub mod world_cmd;
