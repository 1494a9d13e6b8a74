//! What every run builds from a scenario: the equilibrium it is measured against, the mode it runs
//! in, and each player's configuration. The simulator, the player processes and the reports all
//! start from one [`Setup`], so they agree on every number.

use super::{Mode, Scenario};
use crate::core::channel::{Framing, StreamModel};
use crate::core::exact::Integrator;
use crate::core::id::PlayerId;
use crate::core::ne::{self, NeError};
use crate::core::sampling::Sampling;
use crate::player::{LinkCodec, Player, PlayerConfig, Stepping};

/// A scenario ready to run: the equilibrium it is measured against and the mode it runs in.
#[derive(Debug, Clone)]
pub struct Setup {
    /// The scenario it was built from.
    pub scenario: Scenario,
    /// x*, which errors are measured against.
    pub ne: Vec<f64>,
    /// The mode it runs in: the scenario's `run.mode`, or another from [`Setup::in_mode`].
    pub mode: Mode,
}

impl Setup {
    /// Solves the equilibrium; the mode is the scenario's own.
    pub fn new(scenario: Scenario) -> Result<Self, NeError> {
        let ne = ne::solve(scenario.game(), &scenario.init.row(0))?.ne;
        let mode = scenario.mode;
        Ok(Self { scenario, ne, mode })
    }

    /// With the equilibrium another process solved for this scenario (a player's Welcome, from
    /// its coordinator), so that it is not solved again; it must have the game's dimension.
    pub fn solved(scenario: Scenario, ne: Vec<f64>) -> Result<Self, String> {
        let n = scenario.game().dim();
        if ne.len() != n {
            return Err(format!("an equilibrium of {} values for a game of {n} actions", ne.len()));
        }
        if ne.iter().any(|v| !v.is_finite()) {
            return Err("an equilibrium with a value that is not finite".into());
        }
        let mode = scenario.mode;
        Ok(Self { scenario, ne, mode })
    }

    /// The same problem in another mode (for `qnash sim --compare`).
    pub fn in_mode(&self, mode: Mode) -> Self {
        Self { mode, ..self.clone() }
    }

    /// When ticks happen and the bandwidth bound, in this setup's mode.
    pub fn sampling(&self) -> Sampling {
        self.scenario.sampling(self.mode)
    }

    /// How links encode a message: raw f64 in sampled-f64, else the quantized scheme on the
    /// scenario's schedule.
    pub fn codec(&self) -> LinkCodec {
        let n = self.scenario.game.dim();
        match self.mode {
            Mode::SampledF64 => LinkCodec::Float64 { n },
            _ => LinkCodec::quantized(self.scenario.schedule(), n),
        }
    }

    /// Player `id`'s configuration: its neighbours and weights, the gains, the sampling, how it
    /// steps between samples and the codec.
    pub fn player_config(&self, id: PlayerId) -> PlayerConfig {
        self.player_config_with(id, self.codec())
    }

    /// [`Setup::player_config`] with a codec already built (its packers' tables are shared).
    fn player_config_with(&self, id: PlayerId, codec: LinkCodec) -> PlayerConfig {
        let sc = &self.scenario;
        PlayerConfig {
            id,
            game: sc.game.clone(),
            neighbors: sc.graph.neighbors(id.index()).iter().map(|&(j, w)| (PlayerId::from_index(j), w)).collect(),
            alpha: sc.alpha,
            epsilon: sc.epsilon,
            sampling: self.sampling(),
            stepping: match sc.integrator {
                Integrator::Exact => Stepping::Exact,
                Integrator::Rk4 => {
                    Stepping::Rk4 { substeps: sc.substeps().expect("an RK4 scenario is loaded only with its sub-steps within the limit") }
                }
            },
            codec,
            ne: self.ne.clone(),
            refresh_after: None,
        }
    }

    /// The channel of edge (from, to) carrying a stream framed so, or None without a
    /// `[channel]`.
    pub fn stream_model(&self, from: PlayerId, to: PlayerId, framing: Framing) -> Option<StreamModel> {
        let plan = self.scenario.channel.as_ref()?;
        Some(StreamModel::new(plan.spec(from, to), plan.edge_seed(from, to), self.sampling(), framing))
    }

    /// Every player at its initial state.
    pub fn players(&self) -> Vec<Player> {
        let codec = self.codec();
        PlayerId::all(self.scenario.graph.players())
            .map(|id| {
                Player::new(self.player_config_with(id, codec.clone()), self.scenario.init.row(id.index()).into_owned())
                    .expect("a scenario is accepted only with an integrator that steps its game")
            })
            .collect()
    }
}
