//! The run settings, in one shape: the flags of `qnash run` and `qnash coordinator` parse into
//! [`RunSettings`] (clap derives it), its defaults are written once ([`RunSettings::DEFAULT`],
//! over [`RunParams::DEFAULT`]), the launcher passes it on (to the coordinator's config, or as
//! argv to a coordinator in its own process, [`RunSettings::to_args`]), and a resume rebuilds it
//! from the record ([`RunSettings::recorded`]).

use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::proto::{ClockMode, RunParams};
use super::timeouts;
use crate::scenario::limits::TIME_SCALE;

/// Everything a networked run is set up with besides its scenario and where its outputs go.
/// Serialisable, so a record's header can hold it as one value.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, clap::Args)]
pub struct RunSettings {
    /// The clock, telemetry, audit, replay, refresh and tag settings every player gets.
    #[command(flatten)]
    pub params: RunParams,
    /// Lockstep: grant ticks up to this many past the slowest player.
    #[arg(long, default_value_t = RunSettings::DEFAULT.window)]
    pub window: u64,
    /// Real time: stretch the clock while any player is more than K ticks behind (default: the
    /// paper's fixed clock, never stretched).
    #[arg(long, value_name = "K")]
    pub max_lag: Option<u64>,
    /// Seconds the run waits on a player, beyond what its faults explain (a restart that does
    /// not register, a lockstep tick nobody reaches, a state share): then it ends, incomplete.
    /// Default: net::timeouts::WAIT_BOUND (30 s); with --resume, the run's own from its record.
    #[arg(long, value_name = "SECONDS", value_parser = parse_wait)]
    pub wait_bound: Option<Duration>,
}

impl RunSettings {
    pub const DEFAULT: RunSettings = RunSettings { params: RunParams::DEFAULT, window: 1024, max_lag: None, wait_bound: None };

    /// The defaults, for a clock at a time-scale.
    pub fn new(clock: ClockMode, time_scale: f64) -> Self {
        Self { params: RunParams::defaults(clock, time_scale), ..Self::DEFAULT }
    }

    /// What a record's header says the run was set up with.
    pub fn recorded(params: RunParams, window: u64, max_lag: Option<u64>, wait_bound: Duration) -> Self {
        Self { params, window, max_lag, wait_bound: Some(wait_bound) }
    }

    /// How long the run waits on a player beyond what its faults explain.
    pub fn wait_bound(&self) -> Duration {
        self.wait_bound.unwrap_or(timeouts::WAIT_BOUND)
    }

    /// The same settings as flags, for a coordinator in its own process: they parse back into
    /// these settings.
    pub fn to_args(&self) -> Vec<String> {
        let p = &self.params;
        let mut f: Vec<String> = vec![
            "--clock".into(),
            p.clock.as_str().into(),
            "--time-scale".into(),
            format!("{:?}", p.time_scale),
            "--telemetry-every".into(),
            if p.telemetry_every == 0 { "auto".into() } else { p.telemetry_every.to_string() },
            "--audit-every".into(),
            p.audit_every.to_string(),
            "--batch".into(),
            p.batch.to_string(),
            "--history".into(),
            p.history.to_string(),
            "--refresh-after".into(),
            p.refresh_after.to_string(),
            "--auth-tag".into(),
            if p.tag_bytes == 0 { "off".into() } else { p.tag_bytes.to_string() },
            "--tag-every".into(),
            p.tag_every.to_string(),
            "--trajectory".into(),
            p.trajectory.as_str().into(),
            "--window".into(),
            self.window.to_string(),
        ];
        if let Some(l) = self.max_lag {
            f.extend(["--max-lag".into(), l.to_string()]);
        }
        if let Some(w) = self.wait_bound {
            f.extend(["--wait-bound".into(), format!("{:?}", w.as_secs_f64())]);
        }
        f
    }
}

impl Default for RunSettings {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// `--time-scale`: a finite number in [`TIME_SCALE`], checked before anything divides by it.
pub fn parse_time_scale(s: &str) -> Result<f64, String> {
    let (lo, hi) = TIME_SCALE;
    s.parse::<f64>()
        .ok()
        .filter(|v| v.is_finite() && (lo..=hi).contains(v))
        .ok_or_else(|| format!("{s}: expected a number in [{lo}, {hi}]"))
}

/// `--telemetry-every auto` (0) or a number of ticks, at least 1.
pub fn parse_every(s: &str) -> Result<u64, String> {
    match s {
        "auto" => Ok(0),
        n => n.parse::<u64>().ok().filter(|&m| m >= 1).ok_or_else(|| format!("{s}: expected auto or a number of ticks, at least 1")),
    }
}

/// How often players send their states: `--telemetry-every` (0 is auto), resolved for `sc`.
pub fn states_every(telemetry_every: u64, sc: &crate::scenario::Scenario) -> u64 {
    match telemetry_every {
        0 => crate::report::trajectory::auto_every(sc.ticks(), sc.game().blocks()),
        m => m,
    }
}

/// The run's parameters with `auto` made a value for this scenario: how often states are sent
/// and every estimate kept ([`crate::report::trajectory::auto_every`]), and the trajectory's format.
pub fn resolved(p: RunParams, setup: &crate::scenario::Setup) -> RunParams {
    let every = states_every(p.telemetry_every, &setup.scenario);
    let columns = crate::report::trajectory::columns(setup.scenario.game().blocks());
    RunParams { telemetry_every: every, trajectory: p.trajectory.resolved(setup.sampling().ticks, columns), ..p }
}

/// `--auth-tag off` or a number of bytes (1 to 32).
pub fn parse_tag(s: &str) -> Result<u8, String> {
    match s {
        "off" | "0" => Ok(0),
        n => n.parse::<u8>().ok().filter(|b| (1..=32).contains(b)).ok_or_else(|| format!("{s}: expected off or 1..=32 bytes")),
    }
}

/// `--wait-bound`: seconds in (0, 86400].
pub fn parse_wait(s: &str) -> Result<Duration, String> {
    s.parse::<f64>()
        .ok()
        .filter(|v| v.is_finite() && *v > 0.0 && *v <= 86400.0)
        .map(Duration::from_secs_f64)
        .ok_or_else(|| format!("{s}: expected seconds in (0, 86400]"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Flags {
        #[command(flatten)]
        settings: RunSettings,
    }

    fn parse(args: &[String]) -> Result<RunSettings, clap::Error> {
        Flags::try_parse_from(std::iter::once("qnash".to_string()).chain(args.iter().cloned())).map(|f| f.settings)
    }

    #[test]
    fn no_flags_are_the_defaults_and_every_setting_survives_the_trip_through_argv() {
        assert_eq!(parse(&[]).unwrap(), RunSettings::DEFAULT);
        assert_eq!(RunSettings::DEFAULT.to_args().len() % 2, 0);
        assert_eq!(parse(&RunSettings::DEFAULT.to_args()).unwrap(), RunSettings::DEFAULT);
        let params = RunParams {
            clock: ClockMode::Realtime,
            time_scale: 12.5,
            telemetry_every: 3,
            audit_every: 8,
            batch: 7,
            history: 9,
            refresh_after: 0,
            tag_bytes: 0,
            tag_every: 5,
            trajectory: crate::record::TrajectoryFormat::Parquet,
        };
        let s = RunSettings::recorded(params, 17, Some(4), Duration::from_millis(2500));
        assert_eq!(parse(&s.to_args()).unwrap(), s);
        assert_eq!(s.wait_bound(), Duration::from_millis(2500));
        assert_eq!(RunSettings::DEFAULT.wait_bound(), timeouts::WAIT_BOUND);
    }

    #[test]
    fn out_of_range_settings_are_refused_where_they_are_parsed_naming_the_value() {
        for (flag, value) in [("--time-scale", "1e-300"), ("--time-scale", "nan"), ("--wait-bound", "1e300"), ("--auth-tag", "33")] {
            let e = parse(&[flag.to_string(), value.to_string()]).unwrap_err().to_string();
            assert!(e.contains(value), "{flag} {value}: {e}");
        }
        assert!(parse(&["--tag-every".into(), "0".into()]).is_err());
        assert_eq!(parse_tag("off"), Ok(0));
    }
}
