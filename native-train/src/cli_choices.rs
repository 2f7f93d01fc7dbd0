//! The closed sets of choices of the `dynadreamer` command line as clap [`ValueEnum`]s, so
//! `--help` lists each set and clap rejects anything else with that list. Each converts at the
//! call site to what the called function takes (`as_str`, or `From` into the core type): no
//! command's signature names these types. A rollout's `--policy` is `world_cmd::Policy` itself.

use std::ffi::OsStr;

use clap::builder::{EnumValueParser, PossibleValue, TypedValueParser};
use clap::ValueEnum;
use dynadreamer_core::demo::DriverChoice;
use dynadreamer_core::egodyn;
use dynadreamer_core::sim::env;
use dynadreamer_core::wm::model;

/// `--scenario`: the paper's two maps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Scenario {
    Urban,
    Highway,
}

impl Scenario {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Urban => "urban",
            Self::Highway => "highway",
        }
    }
}

impl From<Scenario> for env::Scenario {
    fn from(s: Scenario) -> Self {
        match s {
            Scenario::Urban => Self::Urban,
            Scenario::Highway => Self::Highway,
        }
    }
}

/// `--preset`: the sizes and schedule every config starts from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Preset {
    Paper,
    Cpu,
    Smoke,
}

impl Preset {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Cpu => "cpu",
            Self::Smoke => "smoke",
        }
    }
}

/// `chassis --maneuver`: the standard open-ground maneuvers of `core::sim::maneuver`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Maneuver {
    /// Steady-state circle (ISO 4138).
    SteadyCircle,
    /// Step steer (ISO 7401).
    StepSteer,
    /// Sine sweep.
    SineSweep,
    /// Straight-line braking.
    Brake,
    /// Full-throttle acceleration.
    Accel,
}

impl Maneuver {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::SteadyCircle => "steady-circle",
            Self::StepSteer => "step-steer",
            Self::SineSweep => "sine-sweep",
            Self::Brake => "brake",
            Self::Accel => "accel",
        }
    }
}

/// `egodyn collect --pool`: the training file's vehicles.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Pool {
    /// The paper's 17 randomised variants.
    TrainPool,
    /// Half the draws also scaled geometrically, x0.6-1.15: a wider chassis pool.
    ScaledPool,
}

impl Pool {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::TrainPool => "train-pool",
            Self::ScaledPool => "scaled-pool",
        }
    }
}

/// `eval --conditions`: the paper's evaluation conditions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Condition {
    /// The training pool.
    #[value(name = "S1")]
    S1,
    /// The Fusorosa.
    #[value(name = "S2")]
    S2,
    /// The Microlino.
    #[value(name = "S3")]
    S3,
}

impl Condition {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::S1 => "S1",
            Self::S2 => "S2",
            Self::S3 => "S3",
        }
    }
}

/// `wm train-offline --variant`: which world model the same code builds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum WmVariant {
    /// AdaLN + RoPE + PreMod conditioned on ψ.
    Dynadreamer,
    /// STORM: post-LN blocks, absolute positions, no ψ.
    Storm,
    /// ψ concatenated at the stem, STORM blocks and absolute positions.
    NoModulation,
    /// STORM's world model; ψ exists for the agent only.
    VdStorm,
}

impl From<WmVariant> for model::WmVariant {
    fn from(v: WmVariant) -> Self {
        match v {
            WmVariant::Dynadreamer => Self::Dynadreamer,
            WmVariant::Storm => Self::Storm,
            WmVariant::NoModulation => Self::NoModulation,
            WmVariant::VdStorm => Self::VdStorm,
        }
    }
}

/// `egodyn train --variant`: which ego-dynamics model the same code builds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum EgodynVariant {
    /// Physics features, parameter head, neural tire, bicycle ODE, residual; K_pred = 5.
    Full,
    /// A pure residual MLP predictor: no φ_phys, no parameter head, no L_param.
    NoOde,
    /// The full model trained with K_pred = 1.
    SingleStep,
}

impl From<EgodynVariant> for egodyn::Variant {
    fn from(v: EgodynVariant) -> Self {
        match v {
            EgodynVariant::Full => Self::Full,
            EgodynVariant::NoOde => Self::NoOde,
            EgodynVariant::SingleStep => Self::SingleStep,
        }
    }
}

/// `bench demo --driver`: who drives a demo episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Driver {
    /// The trained actor (the default with weights that have one).
    Agent,
    /// The privileged expert (the default otherwise).
    Expert,
}

impl From<Driver> for DriverChoice {
    fn from(d: Driver) -> Self {
        match d {
            Driver::Agent => Self::Agent,
            Driver::Expert => Self::Expert,
        }
    }
}

/// A [`ValueEnum`]'s parser that trims whitespace first, so a comma-separated list may have
/// spaces after its commas (`--conditions "S1, S2"`); `--help` still lists the values.
#[derive(Clone, Debug)]
pub struct Trimmed<E: ValueEnum + Clone + Send + Sync + 'static>(EnumValueParser<E>);

impl<E: ValueEnum + Clone + Send + Sync + 'static> Trimmed<E> {
    pub fn new() -> Self {
        Self(EnumValueParser::new())
    }
}

impl<E: ValueEnum + Clone + Send + Sync + 'static> Default for Trimmed<E> {
    fn default() -> Self {
        Self::new()
    }
}

impl<E: ValueEnum + Clone + Send + Sync + 'static> TypedValueParser for Trimmed<E> {
    type Value = E;

    fn parse_ref(
        &self,
        cmd: &clap::Command,
        arg: Option<&clap::Arg>,
        value: &OsStr,
    ) -> Result<E, clap::Error> {
        let value = value.to_str().map_or(value, |s| OsStr::new(s.trim()));
        self.0.parse_ref(cmd, arg, value)
    }

    fn possible_values(&self) -> Option<Box<dyn Iterator<Item = PossibleValue> + '_>> {
        self.0.possible_values()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dynadreamer_core::sim::{maneuver, maps};

    /// Every value's clap name is its `as_str`.
    fn names_match<E: ValueEnum>(as_str: impl Fn(&E) -> &'static str) {
        for v in E::value_variants() {
            assert_eq!(v.to_possible_value().unwrap().get_name(), as_str(v));
        }
    }

    fn names<E: ValueEnum>() -> Vec<String> {
        E::value_variants()
            .iter()
            .map(|v| v.to_possible_value().unwrap().get_name().to_string())
            .collect()
    }

    #[test]
    fn clap_names_are_the_strings_the_commands_parse() {
        names_match::<Scenario>(|s| s.as_str());
        names_match::<Preset>(|p| p.as_str());
        names_match::<Maneuver>(|m| m.as_str());
        names_match::<Pool>(|p| p.as_str());
        names_match::<Condition>(|c| c.as_str());
        assert_eq!(names::<Scenario>(), ["urban", "highway"]);
        assert_eq!(names::<Preset>(), ["paper", "cpu", "smoke"]);
        assert_eq!(names::<Pool>(), ["train-pool", "scaled-pool"]);
        assert_eq!(names::<Condition>(), ["S1", "S2", "S3"]);
        for s in Scenario::value_variants() {
            assert_eq!(env::Scenario::parse(s.as_str()).unwrap(), (*s).into());
            assert!(maps::by_name(s.as_str()).is_ok());
        }
        let all: Vec<&str> = maneuver::Maneuver::ALL.iter().map(|m| m.name()).collect();
        assert_eq!(names::<Maneuver>(), all);
        for p in Pool::value_variants() {
            assert!(env::VehicleChoice::pool(p.as_str()).is_some());
        }
    }

    #[test]
    fn variants_convert_to_the_core_types_of_the_same_name() {
        assert_eq!(
            names::<WmVariant>(),
            ["dynadreamer", "storm", "no-modulation", "vd-storm"]
        );
        for v in WmVariant::value_variants() {
            let name = names_of(v);
            assert_eq!(model::WmVariant::parse(&name), Ok((*v).into()));
        }
        assert_eq!(names::<EgodynVariant>(), ["full", "no-ode", "single-step"]);
        for v in EgodynVariant::value_variants() {
            let name = names_of(v);
            assert_eq!(egodyn::Variant::parse(&name), Ok((*v).into()));
        }
        assert_eq!(names::<Driver>(), ["agent", "expert"]);
        for d in Driver::value_variants() {
            let name = names_of(d);
            assert_eq!(DriverChoice::parse(&name).unwrap(), (*d).into());
        }
    }

    fn names_of<E: ValueEnum>(v: &E) -> String {
        v.to_possible_value().unwrap().get_name().to_string()
    }

    #[test]
    fn trimmed_reads_spaced_lists_and_lists_its_values() {
        let cmd = clap::Command::new("t");
        let parse = |s: &str| Trimmed::<Condition>::new().parse_ref(&cmd, None, OsStr::new(s));
        assert_eq!(parse(" S2 ").unwrap(), Condition::S2);
        assert!(parse("S4").is_err());
        let listed: Vec<String> = Trimmed::<Condition>::new()
            .possible_values()
            .unwrap()
            .map(|v| v.get_name().to_string())
            .collect();
        assert_eq!(listed, ["S1", "S2", "S3"]);
    }
}
