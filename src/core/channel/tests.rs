use proptest::prelude::*;

use super::*;

fn spec(capacity_bps: f64, delay: f64, jitter: f64, buffer: u64) -> ChannelSpec {
    ChannelSpec { capacity_bps, delay, jitter, buffer }
}

fn sampling(period: f64, ticks: u64) -> Sampling {
    Sampling { period, ticks, message_bits: 24.0 }
}

#[test]
fn an_idle_channel_delivers_after_the_frames_bits_and_the_delay() {
    let mut c = Channel::new(spec(2400.0, 0.01, 0.0, 100), 1);
    let t = c.send(1.0, 3, None);
    assert_eq!(t.start, 1.0);
    assert_eq!(t.done, 1.0 + 24.0 / 2400.0);
    assert_eq!(t.arrive, t.done + 0.01);
    assert_eq!(c.stats_until(f64::INFINITY).sender_waits, 0);
}

#[test]
fn frames_queue_behind_the_one_on_the_line_and_the_sender_waits_past_the_buffer() {
    // 8 bytes a second; frames of 4 bytes take 0.5 s; the buffer holds two of them, the one on
    // the line included.
    let mut c = Channel::new(spec(64.0, 0.0, 0.0, 8), 1);
    let a = c.send(0.0, 4, Some(f64::INFINITY));
    let b = c.send(0.0, 4, Some(f64::INFINITY));
    let d = c.send(0.0, 4, Some(f64::INFINITY));
    assert_eq!((a.start, b.start, d.start), (0.0, 0.5, 1.0));
    // b fits beside a at once; d waits until a has left the line.
    assert_eq!(b.enter, 0.0);
    assert_eq!(d.enter, 0.5);
    assert_eq!(c.stats_until(f64::INFINITY).sender_waits, 1);
    assert_eq!(c.stats_until(f64::INFINITY).max_sender_wait_s, 0.5);
    assert_eq!(c.stats_until(f64::INFINITY).max_queueing_s, 1.0);
}

#[test]
fn the_tag_goes_with_every_tag_every_th_frame() {
    let m = StreamModel::new(spec(1e6, 0.0, 0.0, 1000), 1, sampling(0.1, 10), Framing { frame_bytes: [5, 3], tag_every: 4, tag_bytes: 7 });
    let bytes: Vec<(u64, u64)> = (0..9).map(|k| m.wire_bytes(k)).collect();
    assert_eq!(bytes, [(5, 0), (3, 0), (3, 0), (3, 7), (3, 0), (3, 0), (3, 0), (3, 7), (3, 0)]);
    let untagged =
        StreamModel::new(spec(1e6, 0.0, 0.0, 1000), 1, sampling(0.1, 10), Framing { frame_bytes: [5, 3], tag_every: 4, tag_bytes: 0 });
    assert_eq!(untagged.wire_bytes(3), (3, 0));
}

#[test]
fn a_saturated_stream_keeps_the_line_busy_and_falls_behind() {
    // 30 bits a period of 0.1 s over 200 bit/s: 1.5 periods a frame.
    let ticks = 100;
    let mut m = StreamModel::new(
        spec(200.0, 0.0, 0.0, 64),
        1,
        sampling(0.1, ticks),
        Framing { frame_bytes: [30 / 8 + 1, 30 / 8 + 1], tag_every: 0, tag_bytes: 0 },
    );
    let end = 10.0;
    let st = m.finish(end);
    assert_eq!(st.frames, ticks);
    let util = st.busy_s / end;
    assert!((0.99..=1.0).contains(&util), "utilisation {util}");
    assert!(st.frames_late > 90, "{} late", st.frames_late);
    assert!(st.max_in_flight > 20, "in flight {}", st.max_in_flight);
    assert!(st.last_arrival > 1.5 * end - 1.0);
}

#[test]
fn a_frame_does_not_wait_for_the_tag_that_follows_it() {
    let framing = |tag_bytes| Framing { frame_bytes: [3, 3], tag_every: 1, tag_bytes };
    let mut tagged = StreamModel::new(spec(2400.0, 0.0, 0.0, 1000), 1, sampling(0.1, 10), framing(100));
    let mut bare = StreamModel::new(spec(2400.0, 0.0, 0.0, 1000), 1, sampling(0.1, 10), framing(0));
    assert_eq!(tagged.arrival(0), bare.arrival(0));
    // Frame 1 queues behind frame 0's tag (100 bytes: a third of a second).
    assert!(tagged.arrival(1) > bare.arrival(1) + 0.2);
    let (t, b) = (tagged.finish(1.0), bare.finish(1.0));
    assert_eq!((t.frames, b.frames), (10, 10), "tags are not frames");
    assert_eq!(t.bytes, 10 * 103);
}

#[test]
fn a_light_stream_is_on_time_and_counts_its_busy_time_exactly() {
    let ticks = 50;
    let mut m =
        StreamModel::new(spec(2400.0, 0.01, 0.0, 64), 1, sampling(0.1, ticks), Framing { frame_bytes: [4, 3], tag_every: 0, tag_bytes: 0 });
    let st = m.finish(5.0);
    let expect = (4.0 + 3.0 * 49.0) * 8.0 / 2400.0;
    assert!((st.busy_s - expect).abs() < 1e-12, "{} vs {expect}", st.busy_s);
    assert_eq!(st.frames_late, 0);
    assert_eq!(st.max_in_flight, 1);
    assert_eq!(st.queueing.quantile(0.99), Some(0.0));
}

#[test]
fn the_quantiles_land_in_the_bucket_of_the_value() {
    let mut h = DelayHistogram::default();
    for _ in 0..99 {
        h.record(0.010);
    }
    h.record(2.0);
    let p50 = h.quantile(0.5).unwrap();
    assert!((0.010..0.010 * 1.1).contains(&p50), "{p50}");
    let max = h.quantile(1.0).unwrap();
    assert!((2.0..2.0 * 1.1).contains(&max), "{max}");
    assert_eq!(DelayHistogram::default().quantile(0.5), None);
    // Hostile sizes stay in the last bucket.
    h.record(1e30);
    h.record(f64::INFINITY);
}

proptest! {
    #[test]
    fn arrivals_keep_the_streams_order_and_repeat_bit_for_bit(
        cap in 50.0f64..1e5, delay in 0.0f64..0.5, jitter in 0.0f64..0.5, seed in any::<u64>(),
        asks in proptest::collection::vec(0u64..5, 1..40),
    ) {
        let s = spec(cap, delay, jitter, 16);
        let mut all = StreamModel::new(s, seed, sampling(0.01, 400), Framing { frame_bytes: [5, 3], tag_every: 8, tag_bytes: 5 });
        let every: Vec<f64> = (0..200).map(|k| all.arrival(k)).collect();
        for w in every.windows(2) {
            prop_assert!(w[1] >= w[0]);
        }
        for (k, a) in every.iter().enumerate() {
            prop_assert!(*a > 0.01 * k as f64, "frame {k} arrived at {a}, before it was sent");
        }
        // Asked in jumps, forgetting as it goes, and once set back below what it forgot: the
        // same f64s.
        let mut jumpy = StreamModel::new(s, seed, sampling(0.01, 400), Framing { frame_bytes: [5, 3], tag_every: 8, tag_bytes: 5 });
        let mut k = 0u64;
        for step in asks {
            k = (k + step).min(199);
            prop_assert_eq!(jumpy.arrival(k).to_bits(), every[k as usize].to_bits());
            jumpy.forget_before(k);
        }
        let back = k / 2;
        prop_assert_eq!(jumpy.arrival(back).to_bits(), every[back as usize].to_bits());
        prop_assert_eq!(jumpy.finish(4.0), all.finish(4.0), "the figures are the stream's alone");
    }
}
