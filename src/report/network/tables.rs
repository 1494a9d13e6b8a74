//! What `qnash run` prints besides the summary, and the bit-rate plot.

use super::{NetFigures, Verdict};
use crate::net::checkpoint::CheckpointOutcome;
use crate::net::coordinator::{FaultReport, NetRun};
use crate::report::plots::{color, write, Panel, Series};
use crate::report::ReportError;
use crate::scenario::Setup;

/// The fault table.
pub fn fault_table(faults: &[FaultReport]) -> String {
    if faults.is_empty() {
        return String::new();
    }
    let mut s = format!(
        "{:>12} {:>8} {:>6} {:>18} {:>16} {:>14}\n",
        "fault", "target", "tick", "window [wall s]", "recovered after", "recovery bits"
    );
    for f in faults {
        let rec = match (f.recovered_after_ticks, f.recovered_after_s) {
            (Some(t), Some(w)) => format!("{t} ticks, {w:.3} s"),
            _ => "NOT RECOVERED".into(),
        };
        let mut notes = match (f.state_lost, f.coalesced) {
            (true, _) => " (state lost)".to_string(),
            (false, true) => " (coalesced: already down)".to_string(),
            _ => String::new(),
        };
        // A kill without checkpoints says nothing here; summary.json has "none".
        if let Some(c) = f.checkpoint.as_ref().filter(|c| **c != CheckpointOutcome::None) {
            notes += &format!(" (checkpoint {c})");
        }
        s += &format!(
            "{:>12} {:>8} {:>6} {:>8.3} - {:>7.3} {:>16} {:>14}{notes}\n",
            f.kind,
            f.target.to_string(),
            f.at_tick,
            f.start_s,
            f.end_s.min(1e9),
            rec,
            f.recovery_bits
        );
    }
    s
}

/// The summary's last line.
pub fn verdict_line(x: &NetFigures) -> String {
    let mut s = format!("verdict: {}", x.verdict.as_str());
    if x.verdict != Verdict::Clean {
        s += &format!(" ({})", x.verdict_reasons.join("; "));
    }
    s
}

/// Bit rate on the wire per player over time (window of `window` ticks) against the bound: every
/// link of a player carries the same frames.
pub fn bitrate_plot(dir: &std::path::Path, setup: &Setup, net: &NetRun) -> Result<(), ReportError> {
    let sampling = setup.sampling();
    let bound = sampling.bound_bps();
    let window = crate::net::coordinator::samples::bitrate_window(sampling.ticks);
    let mut series = Vec::new();
    for (p, rows) in net.rows.iter().enumerate() {
        series.push(Series {
            label: (p == 0).then(|| "wire bit rate, one line per player's links".into()),
            points: rows.bitrate.points(),
            color: color(p),
            dashed: false,
            width: 1,
        });
    }
    series.push(Series {
        label: Some(format!("bound n log2(2L+1)/T = {bound:.1} bit/s")),
        points: vec![(0.0, bound), (sampling.end(), bound)],
        color: color(3),
        dashed: true,
        width: 2,
    });
    let title = format!("Bit rate per edge ({window}-tick window, simulated seconds)");
    write(dir, "bitrate", &[Panel { title, x_label: "t [s]".into(), y_label: "bit/s".into(), log_y: false, legend_low: true, series }])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::id::PlayerId;
    use crate::net::checkpoint::CheckpointError;
    use crate::scenario::faults::Target;

    fn kill(checkpoint: Option<CheckpointOutcome>) -> FaultReport {
        FaultReport {
            kind: "kill",
            target: Target::Player(PlayerId::from_number(5).unwrap()),
            at_tick: 100,
            start_s: 1.0,
            end_s: 1.3,
            end_tick: Some(100),
            recovered_after_ticks: Some(2),
            recovered_after_s: Some(0.01),
            recovery_bits: 640,
            state_lost: false,
            coalesced: false,
            checkpoint,
        }
    }

    #[test]
    fn a_kill_s_row_says_what_became_of_its_checkpoint() {
        let refused = CheckpointOutcome::Refused(CheckpointError::Checksum);
        let t = fault_table(&[kill(Some(refused.clone())), kill(Some(CheckpointOutcome::Restored)), kill(Some(CheckpointOutcome::None))]);
        let rows: Vec<&str> = t.lines().skip(1).collect();
        assert!(rows[0].ends_with(" (checkpoint refused: checksum mismatch)"), "{t}");
        assert!(rows[1].ends_with(" (checkpoint restored)"), "{t}");
        assert!(rows[2].ends_with(" 640"), "{t}");
        let json = serde_json::to_value(kill(Some(refused))).unwrap();
        assert_eq!(json["checkpoint"], "refused: checksum mismatch");
        assert_eq!(serde_json::to_value(kill(None)).unwrap()["checkpoint"], serde_json::Value::Null);
    }
}
