//! The search space: which keys are free, the coordinates the search moves in, the map from a
//! point to a complete parameter set, and the starting points.
//!
//! Why products. Between samples a player integrates a time-invariant flow with its neighbours'
//! estimates held, so for the affine games here the state at tick k depends on alpha, epsilon and
//! gamma only through alpha T, epsilon T and gamma T (`the_run_depends_on_t_only_through_the_products`).
//! The search therefore moves in ln(alpha T lambda_N) (the sampled consensus step, stable below 2),
//! ln(epsilon T theta_F) (the gradient step), ln(gamma T) (zoom-in per tick) and ln(s0 / R) (R the
//! initial spread), and T itself only sets the time axis: the scenario's own, or 0.1 s.

use serde::Serialize;

use super::TuneError;
use crate::core::design::DesignInputs;
use crate::core::game::constants;
use crate::scenario::{Scenario, ScenarioError, Setup, Tunable};
use crate::theory;

/// T when the file leaves it auto and nothing else pins it: the paper's sampling period.
pub const DEFAULT_PERIOD: f64 = 0.1;
/// Levels the outer loop tries when L is auto. More levels buy a faster zoom at more bits a
/// message; past 3 (43 bits for n = 15) the trade has not paid in any game we tried.
pub const LEVELS: [u32; 3] = [1, 2, 3];
/// The longest run a candidate gets; a zoom so slow it needs more is far from the optimum.
pub const MAX_TICKS: u64 = 1500;

/// A complete parameter set for a quantized run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Params {
    pub alpha: f64,
    pub epsilon: f64,
    pub period: f64,
    pub levels: u32,
    /// None: "auto", the least L0 that does not saturate the first message.
    pub initial_levels: Option<u32>,
    pub scale0: f64,
    pub decay: f64,
    pub duration: f64,
}

impl Params {
    pub fn of(sc: &Scenario) -> Self {
        Self {
            alpha: sc.alpha,
            epsilon: sc.epsilon,
            period: sc.period,
            levels: sc.levels,
            initial_levels: sc.initial_levels,
            scale0: sc.scale0,
            decay: sc.decay,
            duration: sc.duration,
        }
    }

    /// Identifies a point for the evaluation cache (values are already rounded).
    pub fn key(&self) -> Vec<u64> {
        let f = [self.alpha, self.epsilon, self.period, self.scale0, self.decay, self.duration];
        f.iter().map(|v| v.to_bits()).chain([self.levels as u64, self.initial_levels.map_or(0, |l| l as u64 + 1)]).collect()
    }

    pub fn ticks(&self) -> u64 {
        crate::core::sampling::tick_count(self.duration, self.period)
    }
}

/// Six significant digits: what tuned.toml shows is exactly what was evaluated.
pub fn round6(v: f64) -> f64 {
    if v == 0.0 || !v.is_finite() {
        return v;
    }
    let scale = 10f64.powi(5 - v.abs().log10().floor() as i32);
    (v * scale).round() / scale
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Coord {
    Consensus,
    Gradient,
    Zoom,
    Scale,
    Period,
}

impl Coord {
    /// Where the exploration samples: the region the optima of the games we tried lie in, well
    /// inside [`Coord::bounds`].
    fn explore(self) -> (f64, f64) {
        match self {
            Coord::Consensus => (0.2, 2.5),
            Coord::Gradient => (0.1, 15.0),
            Coord::Zoom => (0.01, 0.4),
            Coord::Scale => (0.05, 3.0),
            Coord::Period => (0.01, 1.0),
        }
    }

    /// Bounds in the product each coordinate is the log of.
    fn bounds(self) -> (f64, f64) {
        match self {
            Coord::Consensus => (1e-3, 3.0),
            Coord::Gradient => (1e-3, 20.0),
            Coord::Zoom => (1e-3, 1.5),
            Coord::Scale => (1e-3, 1e2),
            Coord::Period => (1e-3, 10.0),
        }
    }
}

#[derive(Debug, Clone)]
pub struct Space {
    coords: Vec<Coord>,
    free: Vec<Tunable>,
    /// The values of fixed keys, and T when it is not searched.
    base: Params,
    pub levels: Vec<u32>,
    /// L0 is the tuner's when the file did not pin it to an integer.
    pub tune_initial_levels: bool,
    pub lambda_n: f64,
    pub theta_f: f64,
    /// R = max over players and components of |x^i(0) - x*|.
    pub spread: f64,
    pub target: f64,
}

impl Space {
    /// A file with auto keys frees exactly those; a complete file frees every tunable key, its
    /// own values one of the starting points.
    pub fn new(setup: &Setup, target: f64) -> Result<Self, TuneError> {
        let sc = &setup.scenario;
        let free: Vec<Tunable> = if sc.is_complete() { Tunable::ALL.to_vec() } else { sc.auto.clone() };
        let is_free = |t: Tunable| free.contains(&t);
        let spread = sc.init.rows().map(|x| x.iter().zip(&setup.ne).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max)).fold(0.0, f64::max);
        if !(spread > 0.0 && spread.is_finite()) {
            return Err(TuneError::Usage(format!("{}: the initial estimates already are the equilibrium; nothing to tune", sc.source)));
        }
        let mut coords = Vec::new();
        for (t, c) in [
            (Tunable::Alpha, Coord::Consensus),
            (Tunable::Epsilon, Coord::Gradient),
            (Tunable::Decay, Coord::Zoom),
            (Tunable::Scale0, Coord::Scale),
        ] {
            if is_free(t) {
                coords.push(c);
            }
        }
        // T matters only when a fixed alpha, epsilon or gamma turns it into a product, or when a
        // channel's capacity and delay (in seconds) decide how late a frame of T comes.
        let pinned = [Tunable::Alpha, Tunable::Epsilon, Tunable::Decay].iter().any(|t| !is_free(*t)) || sc.channel.is_some();
        if is_free(Tunable::Period) && pinned {
            coords.push(Coord::Period);
        }
        let mut base = Params::of(sc);
        if is_free(Tunable::Period) && !sc.is_complete() {
            base.period = DEFAULT_PERIOD;
        }
        let levels = if is_free(Tunable::Levels) { LEVELS.to_vec() } else { vec![sc.levels] };
        let tune_initial_levels = sc.is_complete() || sc.initial_levels.is_none();
        let (_, lambda_n) = sc.spectrum()?;
        let theta_f = constants(sc.game(), &setup.ne, 1.0).theta_f;
        Ok(Self { coords, free, base, levels, tune_initial_levels, lambda_n: lambda_n.max(1e-12), theta_f, spread, target })
    }

    pub fn dim(&self) -> usize {
        self.coords.len()
    }

    pub fn free(&self) -> &[Tunable] {
        &self.free
    }

    /// Whether T is one of the search's coordinates (only when a fixed gain or decay, or a
    /// channel, makes it matter).
    pub fn searches_period(&self) -> bool {
        self.coords.contains(&Coord::Period)
    }

    /// Ticks the scale needs to shrink by the target at zoom gamma T per tick.
    pub fn stay(&self, zoom: f64) -> u64 {
        ((1.0 / self.target).ln() / zoom.max(1e-9)).ceil().min(MAX_TICKS as f64) as u64
    }

    /// Ticks for a run at zoom gamma T: three times [`Space::stay`] and 20 more, so that a run
    /// that settles by `horizon - stay` has shown it stays there while the scale shrank by the
    /// target once more.
    pub fn horizon(&self, zoom: f64) -> u64 {
        (3 * self.stay(zoom) + 20).clamp(20, MAX_TICKS)
    }

    /// The parameters at point `u` with `levels`; L0 auto. Continuous values are rounded to six
    /// significant digits.
    pub fn decode(&self, u: &[f64], levels: u32) -> Params {
        let mut p =
            Params { levels, initial_levels: if self.tune_initial_levels { None } else { self.base.initial_levels }, ..self.base.clone() };
        let val = |c: Coord| {
            let (lo, hi) = c.bounds();
            self.coords.iter().position(|&k| k == c).map(|i| u[i].exp().clamp(lo, hi))
        };
        if let Some(t) = val(Coord::Period) {
            p.period = round6(t);
        }
        let t = p.period;
        if let Some(a) = val(Coord::Consensus) {
            p.alpha = round6(a / (t * self.lambda_n));
        }
        if let Some(e) = val(Coord::Gradient) {
            p.epsilon = round6(e / (t * self.theta_f));
        }
        if let Some(g) = val(Coord::Zoom) {
            p.decay = round6(g / t);
        }
        if let Some(s) = val(Coord::Scale) {
            p.scale0 = round6(s * self.spread);
        }
        if self.free.contains(&Tunable::Duration) {
            p.duration = round6(self.horizon(p.decay * t) as f64 * t);
        }
        p
    }

    /// The point of a parameter set (its free coordinates).
    pub fn encode(&self, p: &Params) -> Vec<f64> {
        let t = p.period;
        let raw = |c: Coord| match c {
            Coord::Consensus => p.alpha * t * self.lambda_n,
            Coord::Gradient => p.epsilon * t * self.theta_f,
            Coord::Zoom => p.decay * t,
            Coord::Scale => p.scale0 / self.spread,
            Coord::Period => t,
        };
        self.coords
            .iter()
            .map(|&c| {
                let (lo, hi) = c.bounds();
                raw(c).clamp(lo, hi).ln()
            })
            .collect()
    }

    /// `count` points of the Halton sequence (bases 2, 3, 5, 7, 11) spread over the exploration
    /// box in log coordinates: deterministic and even, where a rugged cost needs many starts.
    pub fn halton(&self, count: usize) -> Vec<Vec<f64>> {
        const BASES: [u64; 5] = [2, 3, 5, 7, 11];
        let radical = |mut i: u64, b: u64| {
            let (mut f, mut r) = (1.0, 0.0);
            while i > 0 {
                f /= b as f64;
                r += f * (i % b) as f64;
                i /= b;
            }
            r
        };
        (1..=count as u64)
            .map(|i| {
                self.coords
                    .iter()
                    .zip(BASES)
                    .map(|(c, b)| {
                        let (lo, hi) = c.explore();
                        lo.ln() + radical(i, b) * (hi / lo).ln()
                    })
                    .collect()
            })
            .collect()
    }

    /// Where the searches start: the theory's guaranteed design, a point at half the sampled
    /// consensus limit (alpha lambda_N T = 1 < 2), and a complete file's own parameters.
    pub fn starts(&self, setup: &Setup) -> Result<Vec<(&'static str, Params)>, ScenarioError> {
        let t = self.base.period;
        let d = theory::design_for(setup, &DesignInputs::default())?;
        let mut theory_p = self.base.clone();
        // The theory's products carried to this T; its L comes from the outer loop.
        (theory_p.alpha, theory_p.epsilon, theory_p.decay, theory_p.scale0) =
            (d.alpha * d.period / t, d.epsilon * d.period / t, d.gamma * d.period / t, d.scale0);
        let stability = Params {
            alpha: 1.0 / (t * self.lambda_n),
            epsilon: 1.0 / (t * self.theta_f),
            decay: 0.1 / t,
            scale0: self.spread,
            ..self.base.clone()
        };
        let mut out = vec![("theory", theory_p), ("stability", stability)];
        if setup.scenario.is_complete() {
            out.push(("given", Params::of(&setup.scenario)));
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::bits::BitsTo;
    use crate::scenario::PAPER_ENERGY;

    fn run(set: &[&str]) -> (BitsTo, Vec<f64>) {
        let sc = Scenario::from_str(PAPER_ENERGY, "paper", &set.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap();
        let setup = Setup::new(sc).unwrap();
        let mut traj = crate::record::Trajectory::default();
        let rec = crate::sim::simulate_into(&setup, crate::sim::Delivery::OnTime, false, &mut traj);
        (BitsTo::of(&rec, setup.scenario.period), traj.total_errors())
    }

    #[test]
    fn the_run_depends_on_t_only_through_the_products() {
        let (a, ea) = run(&["run.duration=20.0"]);
        let (b, eb) =
            run(&["quantizer.period=0.2", "dynamics.alpha=1.5", "dynamics.epsilon=2.5", "quantizer.decay=0.3", "run.duration=40.0"]);
        assert_eq!(a, b);
        assert_eq!(ea.len(), eb.len());
        for (x, y) in ea.iter().zip(&eb) {
            assert!((x - y).abs() <= 1e-9 * x.abs().max(1e-12), "{x} vs {y}");
        }
        let (c, _) = run(&["dynamics.alpha=1.5", "run.duration=20.0"]);
        assert_ne!(a, c, "alpha T itself does matter");
    }

    #[test]
    fn decode_inverts_encode_and_rounds_to_six_digits() {
        let setup = Setup::new(Scenario::from_str(PAPER_ENERGY, "paper", &[]).unwrap()).unwrap();
        let space = Space::new(&setup, 1e-6).unwrap();
        assert_eq!(space.dim(), 4, "a complete file frees alpha, epsilon, gamma, s0; T is kept");
        let given = Params::of(&setup.scenario);
        let back = space.decode(&space.encode(&given), given.levels);
        for (x, y) in [(back.alpha, given.alpha), (back.epsilon, given.epsilon), (back.decay, given.decay), (back.scale0, given.scale0)] {
            assert!((x - y).abs() <= 1e-5 * y, "{x} vs {y}");
        }
        assert_eq!(back.period, given.period);
        assert_eq!(round6(123.456789), 123.457);
        assert_eq!(round6(-0.000123456789), -0.000123457);
        assert_eq!(space.horizon(0.1), 3 * space.stay(0.1) + 20);
    }
}
