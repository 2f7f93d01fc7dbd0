//! The paper's methods on one backbone (Section VI-A and Table `tab:main_results`): DynaDreamer,
//! STORM, the injection variant VD-STORM and the w/o-Modulation ablation, each as the switches
//! that route ψ_t (the ego-dynamics context, Eq. `eq:ctx`) through the world model and the agent.
//! Every other part of the code asks these switches, never the method's name.
//!
//! | method | ψ computed | transformer blocks | ψ at the token stem | ψ modulates the blocks | the actor-critic reads ψ |
//! |---|---|---|---|---|---|
//! | `dynadreamer` | yes | AdaLN + RoPE + PreMod | no | yes | no |
//! | `storm` | no | post-LN, learned positions | no | no | no |
//! | `no-modulation` | yes | post-LN, learned positions | yes | no | no |
//! | `vd-storm` | yes | post-LN, learned positions | no | no | yes |

use serde::{Deserialize, Serialize};

use super::transformer::BlockKind;

/// Which method the same code builds (`wm.variant` of the configs and `--variant` of the CLI).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WmVariant {
    /// DynaDreamer: AdaLN + RoPE + PreMod conditioned on ψ.
    Dynadreamer,
    /// STORM: post-LN blocks, absolute positions, no ψ.
    Storm,
    /// The w/o-Modulation ablation: ψ concatenated at the stem, STORM's blocks.
    NoModulation,
    /// VD-STORM: STORM's world model, ψ fed to the actor-critic only (tex l. 526).
    VdStorm,
}

/// Where a method routes ψ_t.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MethodSwitches {
    /// The ego-dynamics module runs and ψ_t exists.
    pub computes_psi: bool,
    pub block: BlockKind,
    /// ψ_t is concatenated to [z_t, a_t] at the token stem.
    pub psi_at_stem: bool,
    /// ψ_t modulates the transformer blocks (AdaLN and PreMod, Eq. `eq:adaln`).
    pub psi_modulates_blocks: bool,
    /// The actor and the critic read ψ_t after [z_t, h_{t−1}].
    pub actor_reads_psi: bool,
}

impl WmVariant {
    /// The method's switches (the table of this module's header).
    pub const fn switches(self) -> MethodSwitches {
        let storm = MethodSwitches {
            computes_psi: false,
            block: BlockKind::PostNorm,
            psi_at_stem: false,
            psi_modulates_blocks: false,
            actor_reads_psi: false,
        };
        match self {
            Self::Dynadreamer => MethodSwitches {
                computes_psi: true,
                block: BlockKind::Modulated,
                psi_modulates_blocks: true,
                ..storm
            },
            Self::Storm => storm,
            Self::NoModulation => MethodSwitches {
                computes_psi: true,
                psi_at_stem: true,
                ..storm
            },
            Self::VdStorm => MethodSwitches {
                computes_psi: true,
                actor_reads_psi: true,
                ..storm
            },
        }
    }

    /// Whether the variant computes ψ (every variant but STORM).
    pub fn uses_psi(self) -> bool {
        self.switches().computes_psi
    }

    pub fn parse(name: &str) -> std::result::Result<Self, String> {
        match name {
            "dynadreamer" => Ok(Self::Dynadreamer),
            "storm" => Ok(Self::Storm),
            "no-modulation" => Ok(Self::NoModulation),
            "vd-storm" => Ok(Self::VdStorm),
            other => Err(format!(
                "unknown world-model variant `{other}`; choose dynadreamer, storm, no-modulation or vd-storm"
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// ψ reaches exactly one place in each ψ-reading method, and nothing reads a ψ that is
    /// not computed.
    #[test]
    fn each_method_routes_psi_to_one_place() {
        for v in [
            WmVariant::Dynadreamer,
            WmVariant::Storm,
            WmVariant::NoModulation,
            WmVariant::VdStorm,
        ] {
            let s = v.switches();
            let readers = [s.psi_at_stem, s.psi_modulates_blocks, s.actor_reads_psi]
                .iter()
                .filter(|&&r| r)
                .count();
            assert_eq!(readers, usize::from(s.computes_psi), "{v:?}");
            assert_eq!(
                s.psi_modulates_blocks,
                s.block == BlockKind::Modulated,
                "{v:?}"
            );
        }
        assert!(WmVariant::VdStorm.switches().actor_reads_psi);
        assert!(WmVariant::parse("dreamer").is_err());
    }
}
