//! A game of one's own, run through the library: its Nash equilibrium, `qnash sim`, and a
//! networked run with every player its own process over TCP, with the same report and verdict
//! as `qnash run`.
//!
//! The game is not affine, so it is none of the built-in kinds: a Cournot market whose firms'
//! costs grow as the fourth power of their output. Firm i sells q_i at the price a - b·S (S the
//! total output) and pays c_i·q_i + k·q_i⁴/4, so its cost is
//!
//!   J_i(q) = c_i·q_i + k·q_i⁴/4 - q_i·(a - b·S),
//!
//! with own gradient c_i + k·q_i³ - a + b·S + b·q_i. Its Jacobian is diag(3k·q_i²) + b(I + 11ᵀ),
//! so the game is strongly monotone with μ ≥ b, and its equilibrium unique.
//!
//! `cargo run --release --example custom_game` runs all three. With arguments, this binary is the
//! whole `qnash` command line that also knows the kind `convex-cournot`: that is how the launcher
//! starts the coordinator and the players (it re-executes the running binary), and it works for
//! a person too (`cargo run --release --example custom_game -- tune my-market.toml`).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use qnash::app::{self, AppError, SimOptions};
use qnash::core::game::Game;
use qnash::net::launch::{NetOptions, RunOptions};
use qnash::net::proto::ClockMode;

/// The game: what the dynamics need from it, and nothing else.
#[derive(Debug)]
struct ConvexCournot {
    intercept: f64,
    slope: f64,
    curvature: f64,
    marginal_cost: Vec<f64>,
    blocks: Vec<usize>,
}

impl Game for ConvexCournot {
    fn name(&self) -> &str {
        "convex-cournot"
    }
    fn blocks(&self) -> &[usize] {
        &self.blocks
    }
    fn cost(&self, i: usize, q: &[f64]) -> f64 {
        let price = self.intercept - self.slope * q.iter().sum::<f64>();
        self.marginal_cost[i] * q[i] + self.curvature * q[i].powi(4) / 4.0 - q[i] * price
    }
    fn own_gradient(&self, i: usize, q: &[f64], out: &mut [f64]) {
        let total: f64 = q.iter().sum();
        out[0] = self.marginal_cost[i] + self.curvature * q[i].powi(3) - self.intercept + self.slope * (total + q[i]);
    }
}

/// `[game]` of a scenario of this kind, less `kind`: a field it does not know is refused by name.
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Params {
    intercept: f64,
    slope: f64,
    curvature: f64,
    marginal_cost: Vec<f64>,
}

impl ConvexCournot {
    fn new(p: Params) -> Result<Self, String> {
        if !(p.slope > 0.0 && p.slope.is_finite()) {
            return Err(format!("slope must be positive and finite (it makes the game strongly monotone), got {}", p.slope));
        }
        if !(p.curvature >= 0.0 && p.curvature.is_finite()) {
            return Err(format!("curvature must be finite and at least 0, got {}", p.curvature));
        }
        if !p.intercept.is_finite() {
            return Err(format!("intercept must be finite, got {}", p.intercept));
        }
        if p.marginal_cost.len() < 2 || p.marginal_cost.iter().any(|c| !c.is_finite()) {
            return Err("marginal_cost needs a finite number for each of at least 2 firms".into());
        }
        let blocks = vec![1; p.marginal_cost.len()];
        Ok(Self { intercept: p.intercept, slope: p.slope, curvature: p.curvature, marginal_cost: p.marginal_cost, blocks })
    }
}

/// Six firms on a ring; everything but `[game]` is as in any scenario file. The gains and the
/// quantizer are `qnash tune`'s for this file, rounded (`cargo run --release --example
/// custom_game -- tune results/custom-game/convex-cournot.toml`).
const SCENARIO: &str = r#"name = "convex-cournot"
description = "6 firms with quartic costs on a ring: a non-affine game from examples/custom_game.rs"

[game]
kind = "convex-cournot"
intercept = 10.0
slope = 1.0
curvature = 0.5
marginal_cost = [1.0, 1.2, 1.4, 1.6, 1.8, 2.0]

[graph]
kind = "ring"

[init]
actions = [0, 0, 0, 0, 0, 0]

[dynamics]
alpha = 4.5
epsilon = 15.0

[quantizer]
period = 0.1
levels = 1
initial_levels = "auto"
scale0 = 1.1
decay = 0.53

[run]
duration = 60.0
"#;

fn main() -> ExitCode {
    // First, in every process this binary becomes: the coordinator and the players parse the
    // scenario's text again and must know the kind.
    if let Err(e) = qnash::scenario::games::register("convex-cournot", ConvexCournot::new) {
        eprintln!("Error: {e}");
        return ExitCode::FAILURE;
    }
    if std::env::args_os().len() > 1 {
        return qnash::cli::main();
    }
    match demo() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("Error: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}

fn demo() -> Result<(), AppError> {
    let out = PathBuf::from("results").join("custom-game");
    let file = out.join("convex-cournot.toml");
    std::fs::create_dir_all(&out).map_err(|e| AppError::Usage(format!("create {}: {e}", out.display())))?;
    std::fs::write(&file, SCENARIO).map_err(|e| AppError::Usage(format!("write {}: {e}", file.display())))?;

    let eq = app::ne(Some(&file), &[])?;
    let ne: Vec<String> = eq.ne.iter().map(|x| format!("{x:.6}")).collect();
    println!("Nash equilibrium ({}, residual {:.1e}): [{}]\n", eq.method, eq.residual, ne.join(", "));

    println!("== qnash sim ==");
    app::sim(&SimOptions::new(Some(&file), Some(out.join("sim"))))?;

    println!("\n== qnash run (lockstep, a process a player) ==");
    networked(&file, out.join("run"))
}

/// The networked run, as `qnash run` makes it: this binary is started again as the coordinator
/// and as each player.
fn networked(file: &Path, out: PathBuf) -> Result<(), AppError> {
    let mut net = NetOptions::new(Some(file.to_path_buf()), ClockMode::Lockstep, 1.0);
    net.out = Some(out);
    let opts = RunOptions { progress: true, ..RunOptions::plain(net) };
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| AppError::Usage(format!("start the event loop: {e}")))?;
    runtime.block_on(app::run(opts, qnash::cli::shutdown_on_signals()))
}
