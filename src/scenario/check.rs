//! Checking a parsed scenario, section by section, with errors that name the file, the key and
//! the line; and the `--set` overrides.

use super::auto::{Param, Tunable};
use super::init::Init;
use super::limits::{self, MAX_LEVELS, MAX_NAME_BYTES, MAX_PERIOD, MAX_SUBSTEPS, MAX_TICKS};
use super::raw::{LevelsSpec, RawDynamics, RawInit, RawQuantizer};
use super::ScenarioError;
use crate::core::dynamics::default_substeps;
use crate::core::exact::{ExactError, Integrator};
use crate::core::game::Game;

/// The line of `key` ("table.key") in a TOML text, by a scan of table headers and assignments.
pub fn key_line(text: &str, key: &str) -> Option<usize> {
    let (table, leaf) = key.rsplit_once('.').unwrap_or(("", key));
    let mut current = String::new();
    for (idx, line) in text.lines().enumerate() {
        let t = line.trim();
        if let Some(h) = t.strip_prefix('[') {
            current = h.trim_start_matches('[').split(']').next().unwrap_or("").trim().to_string();
            continue;
        }
        if current == table {
            if let Some((k, _)) = t.split_once('=') {
                if k.trim().trim_matches('"') == leaf {
                    return Some(idx + 1);
                }
            }
        }
    }
    None
}

/// Where errors point: the file as the user wrote it.
pub(super) struct Ctx<'a> {
    pub(super) file: &'a str,
    pub(super) text: &'a str,
}

impl Ctx<'_> {
    pub(super) fn err(&self, key: &str, msg: impl Into<String>) -> ScenarioError {
        ScenarioError::Invalid { file: self.file.into(), key: key.into(), line: key_line(self.text, key), msg: msg.into() }
    }

    pub(super) fn finite(&self, key: &str, v: f64) -> Result<f64, ScenarioError> {
        if v.is_finite() {
            Ok(v)
        } else {
            Err(self.err(key, format!("must be a finite number, got {v}")))
        }
    }

    /// A game parameter: finite and of magnitude at most [`limits::MAX_MAGNITUDE`], since larger
    /// ones overflow once the game multiplies them (an infinite H sends the SVD into a loop that
    /// never converges).
    pub(super) fn game_param(&self, key: &str, v: f64) -> Result<f64, ScenarioError> {
        if self.finite(key, v)?.abs() > limits::MAX_MAGNITUDE {
            return Err(self.err(key, format!("{v:e} is larger in magnitude than the limit of {:e}", limits::MAX_MAGNITUDE)));
        }
        Ok(v)
    }

    pub(super) fn game_params<'v>(&self, key: &str, vs: impl IntoIterator<Item = &'v f64>) -> Result<(), ScenarioError> {
        for v in vs {
            self.game_param(key, *v)?;
        }
        Ok(())
    }

    pub(super) fn positive(&self, key: &str, v: f64) -> Result<f64, ScenarioError> {
        if self.finite(key, v)? > 0.0 {
            Ok(v)
        } else {
            Err(self.err(key, format!("must be > 0, got {v}")))
        }
    }

    /// A tunable number: the value written, else (absent or "auto") its placeholder, recorded
    /// in `auto`. Any other word is refused.
    pub(super) fn param(&self, which: Tunable, p: Option<&Param>, auto: &mut Vec<Tunable>) -> Result<Option<f64>, ScenarioError> {
        match p {
            Some(Param::Num(v)) => Ok(Some(*v)),
            Some(Param::Word(w)) if w != "auto" => Err(self.err(which.key(), format!("must be a number or \"auto\", got \"{w}\""))),
            _ => {
                auto.push(which);
                Ok(None)
            }
        }
    }

    pub(super) fn all_finite<'v>(&self, key: &str, vs: impl IntoIterator<Item = &'v f64>) -> Result<(), ScenarioError> {
        for v in vs {
            self.finite(key, *v)?;
        }
        Ok(())
    }
}

/// Applies one `table.key=value` override; the value is parsed as TOML, else taken as a string.
pub fn apply_override(table: &mut toml::Table, arg: &str) -> Result<(), ScenarioError> {
    let bad = |msg: &str| ScenarioError::Override { arg: arg.into(), msg: msg.into() };
    let (path, raw) = arg.split_once('=').ok_or_else(|| bad("expected key.path=value"))?;
    let wrapped = format!("v = {raw}");
    super::scan::scan(&wrapped).map_err(|t| bad(&t.msg))?;
    let value = match toml::from_str::<toml::Table>(&wrapped) {
        Ok(mut t) => t.remove("v").expect("parsed table has v"),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    let parts: Vec<&str> = path.trim().split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(bad("empty key segment"));
    }
    let mut cur = table;
    for p in &parts[..parts.len() - 1] {
        let entry = cur.entry(p.to_string()).or_insert_with(|| toml::Value::Table(Default::default()));
        cur = entry.as_table_mut().ok_or_else(|| bad(&format!("`{p}` is not a table")))?;
    }
    cur.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

/// The scenario's name is the folder `results/<name>/` a run writes to, so it must be one plain
/// path component: a separator or `..` would write outside `results/`, a leading dot hides the
/// folder (or, as `.`, is `results/` itself), and control characters garble every listing.
/// `derived` says the name came from the file's name, not from the `name` key.
pub(super) fn name(name: &str, derived: bool, cx: &Ctx) -> Result<(), ScenarioError> {
    let why = if name.is_empty() {
        "must not be empty".to_string()
    } else if name.len() > MAX_NAME_BYTES {
        format!("{} bytes is more than the limit of {MAX_NAME_BYTES} bytes (a folder name)", name.len())
    } else if name.contains(['/', '\\']) {
        "contains a path separator: it names the folder results/<name>/ and must not leave it".into()
    } else if name.starts_with('.') {
        "starts with a dot: `.` and `..` name folders outside results/<name>/, and a leading dot hides the folder".into()
    } else if let Some(c) = name.chars().find(|c| c.is_control()) {
        format!("contains the control character {:?}", c)
    } else {
        return Ok(());
    };
    let from = if derived { " (the file's name; set `name` to another)" } else { "" };
    Err(cx.err("name", format!("\"{}\"{from} {why}", crate::net::printable(name, 60))))
}

/// x^i(0) for each player: N rows of n, given whole or as actions plus a per-player offset.
pub(super) fn init(raw: RawInit, big_n: usize, n: usize, cx: &Ctx) -> Result<Init, ScenarioError> {
    let init = match (raw.estimates, raw.actions) {
        (Some(_), Some(_)) => return Err(cx.err("init.actions", "give either init.estimates or init.actions, not both")),
        (None, None) if raw.offset_step.is_some() => return Err(cx.err("init.offset_step", "only applies with init.actions")),
        // A new user's first file: every estimate starts at zero.
        (None, None) => Init::Shifted { actions: vec![0.0; n], step: 0.0, players: big_n },
        (Some(rows), None) => {
            if raw.offset_step.is_some() {
                return Err(cx.err("init.offset_step", "only applies with init.actions"));
            }
            if rows.len() != big_n {
                return Err(cx.err("init.estimates", format!("needs N = {big_n} rows, got {}", rows.len())));
            }
            if let Some((i, r)) = rows.iter().enumerate().find(|(_, r)| r.len() != n) {
                return Err(cx.err("init.estimates", format!("row {} has {} values, expected n = {n}", i + 1, r.len())));
            }
            for row in &rows {
                cx.all_finite("init", row)?;
            }
            Init::Rows(rows)
        }
        (None, Some(actions)) => {
            if actions.len() != n {
                return Err(cx.err("init.actions", format!("needs n = {n} values, got {}", actions.len())));
            }
            let step = cx.finite("init.offset_step", raw.offset_step.unwrap_or(0.0))?;
            cx.all_finite("init", &actions)?;
            let init = Init::Shifted { actions, step, players: big_n };
            // The last row is the furthest out: finite there, finite everywhere.
            cx.all_finite("init", init.row(big_n - 1).iter())?;
            init
        }
    };
    Ok(init)
}

/// A positive tunable number, or its placeholder when auto.
fn positive_param(cx: &Ctx, which: Tunable, p: Option<&Param>, auto: &mut Vec<Tunable>) -> Result<f64, ScenarioError> {
    match cx.param(which, p, auto)? {
        Some(v) => cx.positive(which.key(), v),
        None => Ok(which.placeholder()),
    }
}

/// `dynamics.integrator`: exact by default, since every built-in game is affine.
/// Exact is refused for a game that is not affine, naming the game.
pub(super) fn integrator(d: &RawDynamics, game: &dyn Game, cx: &Ctx) -> Result<Integrator, ScenarioError> {
    let chosen = match d.integrator.as_deref() {
        None => return Ok(if game.as_affine().is_some() { Integrator::Exact } else { Integrator::Rk4 }),
        Some(s) => Integrator::parse(s)
            .ok_or_else(|| cx.err("dynamics.integrator", format!("must be \"exact\" or \"rk4\", got \"{}\"", s.escape_debug())))?,
    };
    if chosen == Integrator::Exact && game.as_affine().is_none() {
        return Err(cx.err("dynamics.integrator", ExactError::NotAffine { game: game.name().into() }.to_string()));
    }
    Ok(chosen)
}

/// (alpha, epsilon, explicit substeps).
pub(super) fn dynamics(d: &RawDynamics, cx: &Ctx, auto: &mut Vec<Tunable>) -> Result<(f64, f64, Option<usize>), ScenarioError> {
    let alpha = positive_param(cx, Tunable::Alpha, d.alpha.as_ref(), auto)?;
    let epsilon = positive_param(cx, Tunable::Epsilon, d.epsilon.as_ref(), auto)?;
    if d.substeps == Some(0) {
        return Err(cx.err("dynamics.substeps", "must be >= 1"));
    }
    if let Some(s) = d.substeps.filter(|&s| s > MAX_SUBSTEPS) {
        return Err(cx.err("dynamics.substeps", format!("{s} is more than the limit of {MAX_SUBSTEPS} per period")));
    }
    Ok((alpha, epsilon, d.substeps))
}

/// The quantizer's checked values.
pub(super) struct Quantizer {
    pub(super) period: f64,
    pub(super) levels: u32,
    pub(super) initial_levels: Option<u32>,
    pub(super) scale0: f64,
    pub(super) decay: f64,
}

pub(super) fn quantizer(q: &RawQuantizer, cx: &Ctx, auto: &mut Vec<Tunable>) -> Result<Quantizer, ScenarioError> {
    let period = positive_param(cx, Tunable::Period, q.period.as_ref(), auto)?;
    if period > MAX_PERIOD {
        return Err(cx.err("quantizer.period", format!("T = {period} s is more than the limit of {MAX_PERIOD} s")));
    }
    let levels = match cx.param(Tunable::Levels, q.levels.as_ref(), auto)? {
        None => Tunable::Levels.placeholder(),
        Some(l) if l.fract() != 0.0 || !(1.0..=MAX_LEVELS as f64).contains(&l) => {
            return Err(cx.err("quantizer.levels", format!("L must be an integer in 1..={MAX_LEVELS}, got {l}")))
        }
        Some(l) => l,
    };
    let initial_levels = match &q.initial_levels {
        None => None,
        Some(LevelsSpec::Word(w)) if w == "auto" => None,
        Some(LevelsSpec::Word(w)) => {
            return Err(cx.err("quantizer.initial_levels", format!("must be an integer >= 1 or \"auto\", got \"{w}\"")))
        }
        Some(LevelsSpec::Fixed(l)) if (1..=MAX_LEVELS).contains(l) => Some(*l as u32),
        Some(LevelsSpec::Fixed(l)) => return Err(cx.err("quantizer.initial_levels", format!("L0 must be in 1..={MAX_LEVELS}, got {l}"))),
    };
    let scale0 = positive_param(cx, Tunable::Scale0, q.scale0.as_ref(), auto)?;
    let decay = match cx.param(Tunable::Decay, q.decay.as_ref(), auto)? {
        None => Tunable::Decay.placeholder(),
        Some(v) => cx.finite("quantizer.decay", v)?,
    };
    if decay < 0.0 {
        return Err(cx.err("quantizer.decay", format!("gamma must be >= 0, got {decay}")));
    }
    Ok(Quantizer { period, levels: levels as u32, initial_levels, scale0, decay })
}

/// run.duration, or its placeholder when auto; at most `MAX_TICKS` periods.
pub(super) fn duration(p: Option<&Param>, period: f64, cx: &Ctx, auto: &mut Vec<Tunable>) -> Result<f64, ScenarioError> {
    let d = positive_param(cx, Tunable::Duration, p, auto)?;
    if d / period > MAX_TICKS as f64 {
        let msg = format!("{:.3e} ticks of T = {period} s is more than the limit of {MAX_TICKS} ticks", d / period);
        return Err(cx.err("run.duration", msg));
    }
    Ok(d)
}

/// The default RK4 sub-steps per period, from the flow's largest rate, which large gains can
/// push past any bound.
pub(super) fn substeps(period: f64, rate: f64, cx: &Ctx) -> Result<usize, ScenarioError> {
    if rate.is_nan() {
        return Err(cx.err("game", "the pseudo-gradient is not finite near x(0), where its Jacobians were sampled for the flow's rate"));
    }
    let s = period * rate / 0.05;
    if !s.is_finite() || s > MAX_SUBSTEPS as f64 {
        let msg = format!("alpha and epsilon need {s:.3e} RK4 sub-steps per period (T times the flow's rate / 0.05), more than the limit of {MAX_SUBSTEPS}: lower the gains or T");
        return Err(cx.err("dynamics.alpha", msg));
    }
    Ok(default_substeps(period, rate))
}

/// The automatic L0 obeys the same limit as an explicit one: max |x^i(0)| / s0 bounds it.
pub(super) fn auto_initial_levels(init: &Init, scale0: f64, cx: &Ctx) -> Result<(), ScenarioError> {
    let m = init.max_abs();
    let l0 = (m / scale0 - 0.5).ceil();
    if !l0.is_finite() || l0 > MAX_LEVELS as f64 {
        let msg = format!("initial estimates up to {m:.3e} at s0 = {scale0} need L0 = {l0:.3e} levels, more than the limit of {MAX_LEVELS}: scale them down, raise quantizer.scale0 or set quantizer.initial_levels");
        return Err(cx.err("init", msg));
    }
    Ok(())
}
