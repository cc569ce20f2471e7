//! `rig bench signing`: what MAVLink 2 signing costs the bridge per frame, measured in-process
//! on the bridge's own encoder and parser: a HIL_SENSOR frame encoded unsigned and signed, and
//! parsed without a key and with one (the signature and the timestamp rules checked). Each
//! sample times a batch of frames (the clock's own cost spread over the batch); p50 / p99 per
//! frame and the signed / unsigned ratios are printed and written as JSON.

use std::time::Instant;

use anyhow::Result;
use serde_json::{Value, json};

use bridge::link::{Encoder, FrameParser, LinkStats};
use bridge::mavlink::dialects::common::{HIL_SENSOR_DATA, HilSensorUpdatedFlags, MavMessage};
use bridge::signing::SecretKey;
use rig::stats::NsHistogram;

/// Frames per timed batch.
const BATCH: usize = 64;

/// A HIL_SENSOR as the bridge sends it at every IMU sample.
fn hil_sensor(k: u64) -> MavMessage {
    let x = k as f32 * 1e-3;
    MavMessage::HIL_SENSOR(HIL_SENSOR_DATA {
        time_usec: 4_000 * k,
        xacc: 0.01 + x,
        yacc: -0.02,
        zacc: -9.8,
        xgyro: 0.001,
        ygyro: -0.002 + x,
        zgyro: 0.0,
        xmag: 0.21,
        ymag: 0.0,
        zmag: 0.42,
        abs_pressure: 1013.25,
        diff_pressure: 0.0,
        pressure_alt: 1.0 + x,
        temperature: 20.0,
        fields_updated: HilSensorUpdatedFlags::all(),
        id: 0,
    })
}

/// Per-frame time of `op` over `batches` batches \[ns\].
fn time(batches: usize, mut op: impl FnMut(u64)) -> NsHistogram {
    let mut h = NsHistogram::new();
    let mut k = 0;
    for _ in 0..batches {
        let t0 = Instant::now();
        for _ in 0..BATCH {
            op(k);
            k += 1;
        }
        h.record(t0.elapsed().as_nanos() as u64 / BATCH as u64);
    }
    h
}

/// The signing benchmark: `batches` batches of `BATCH` frames per row.
pub fn signing(batches: usize) -> Result<Value> {
    let key = SecretKey::new([0x5A; 32]);
    let now = bridge::signing::timestamp_from_unix_us(1_797_000_000_000_000);
    let mut plain = Encoder::new(1, 51);
    let mut signed = Encoder::signed(1, 51, key.clone(), 0);
    signed.set_clock(now);
    // frames to parse, made once: a parser run consumes them in order
    let frames = |enc: &mut Encoder| -> Vec<Vec<u8>> {
        (0..(batches * BATCH) as u64)
            .map(|k| enc.encode(&hil_sensor(k)))
            .collect()
    };
    let plain_frames = frames(&mut Encoder::new(1, 51));
    let mut enc = Encoder::signed(1, 51, key.clone(), 0);
    enc.set_clock(now);
    let signed_frames = frames(&mut enc);

    let encode_plain = time(batches, |k| {
        std::hint::black_box(plain.encode(&hil_sensor(k)));
    });
    let encode_signed = time(batches, |k| {
        std::hint::black_box(signed.encode(&hil_sensor(k)));
    });
    let parse = |mut p: FrameParser, frames: &[Vec<u8>]| -> (NsHistogram, LinkStats) {
        let mut stats = LinkStats::default();
        p.set_clock(now);
        let h = time(batches, |k| {
            p.push(&frames[k as usize], &mut stats);
            std::hint::black_box(p.next(&mut stats));
        });
        (h, stats)
    };
    let (parse_plain, s_plain) = parse(FrameParser::new(), &plain_frames);
    let (parse_signed, s_signed) = parse(FrameParser::signed(key), &signed_frames);
    let n = (batches * BATCH) as u64;
    anyhow::ensure!(
        s_plain.frames_rx == n && s_signed.frames_rx == n && s_signed.errors() == 0,
        "frames lost in the benchmark: plain {s_plain:?}, signed {s_signed:?}"
    );

    let row = |h: &NsHistogram| {
        let p = h.percentiles();
        (p.p50_ns, p.p99_ns)
    };
    let rows = [
        ("encode HIL_SENSOR", row(&encode_plain), row(&encode_signed)),
        ("parse HIL_SENSOR", row(&parse_plain), row(&parse_signed)),
    ];
    println!(
        "MAVLink 2 signing, per frame ({} frames per row, in batches of {BATCH}):",
        batches * BATCH
    );
    println!(
        "{:<20} {:>14} {:>14} {:>14} {:>14} {:>9}",
        "", "unsigned p50", "unsigned p99", "signed p50", "signed p99", "p50 ratio"
    );
    let mut doc = serde_json::Map::new();
    for (name, (u50, u99), (s50, s99)) in rows {
        let ratio = s50 as f64 / u50.max(1) as f64;
        println!(
            "{name:<20} {:>11} ns {:>11} ns {:>11} ns {:>11} ns {ratio:>9.2}",
            u50, u99, s50, s99
        );
        doc.insert(
            name.split(' ').next().unwrap_or(name).to_owned(),
            json!({"unsigned_p50_ns": u50, "unsigned_p99_ns": u99,
                   "signed_p50_ns": s50, "signed_p99_ns": s99, "p50_ratio": ratio}),
        );
    }
    doc.insert("frames".into(), json!(batches * BATCH));
    Ok(Value::Object(doc))
}
