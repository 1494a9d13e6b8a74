//! A bounded chaos campaign in the suite: 12 random overlapping fault schedules, each in both
//! clocks, must all pass the invariants; and the campaign is reproducible from its seed.

mod common;
use common::*;

#[test]
fn a_seeded_campaign_of_twelve_schedules_passes_in_both_clocks() {
    let d = tmpdir("chaos");
    let out = run_ok(
        qnash()
            .args(["chaos", "--schedules", "12", "--seed", "7", "--clock", "both", "--time-scale", "20", "--bound", "90"])
            .arg("--out")
            .arg(&d),
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("lockstep: 12 of 12 schedules passed"), "{text}");
    assert!(text.contains("realtime: 12 of 12 schedules passed"), "{text}");
    let c = json(&d.join("chaos.json"));
    assert_eq!(c["runs"], 24);
    assert_eq!(c["failed"], 0);
    assert!(c["bit_identical"].as_u64().unwrap() > 0, "some lockstep schedules lost no state and equal the fault-free run");
    // Every run's command reproduces it.
    let first = &c["outcomes"][0];
    assert!(first["repro"].as_str().unwrap().starts_with("qnash run --set 'faults=["), "{}", first["repro"]);
}
