//! Fuzz target for the bridge's MAVLink input: byte streams built from valid frames of every
//! message the bridge reads (with arbitrary field values, NaN and infinities included), then
//! mutated (bit flips, truncation, duplication, garbage), delivered in arbitrary chunks to the
//! streaming parser; every decoded HIL_ACTUATOR_CONTROLS goes through the actuator decoding
//! (px4-sim mode) and every message through the offboard vehicle's state machine (offboard
//! mode: commands, mode changes, attitude and position targets), whose output must be finite.
//! The properties: never a panic, every byte accounted for, and an unmutated stream decodes to
//! exactly the frames that were sent. A second target does the same over a signed link
//! (`fuzz_signed_mavlink_input`: wrong keys, unsigned frames, replays, rewritten timestamps).
//!
//! proptest rather than cargo-fuzz, so that it runs on the stable toolchain in the normal test
//! suite (`QUADRIG_FUZZ_CASES`, default 2000); `QUADRIG_FUZZ_CASES=1000000` runs a campaign
//! (`docs/fuzzing.md`).
#![allow(clippy::unwrap_used)] // test code

use bridge::config::ActuatorLaw;
use bridge::hil::{ActuatorMap, decode_actuators};
use bridge::link::{Encoder, FrameParser, LinkStats};
use bridge::mavlink::dialects::common::*;
use bridge::vehicle::{Output, ThrustMap, Vehicle};
use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};

/// f32 values with the edge cases over-represented.
fn float() -> impl Strategy<Value = f32> {
    prop_oneof![
        3 => -2.0f32..2.0,
        1 => prop::sample::select(vec![
            f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MAX, f32::MIN, -0.0, 1e-45,
        ]),
        1 => any::<f32>(),
    ]
}

/// A message the bridge reads, with arbitrary contents.
fn message() -> impl Strategy<Value = MavMessage> {
    prop_oneof![
        (
            any::<u64>(),
            prop::collection::vec(float(), 16),
            any::<u8>(),
            any::<u64>()
        )
            .prop_map(|(t, c, mode, flags)| {
                let mut controls = [0.0f32; 16];
                controls.copy_from_slice(&c);
                MavMessage::HIL_ACTUATOR_CONTROLS(HIL_ACTUATOR_CONTROLS_DATA {
                    time_usec: t,
                    flags: HilActuatorControlsFlags::from_bits_truncate(flags),
                    controls,
                    mode: MavModeFlag::from_bits_truncate(mode),
                })
            }),
        (any::<u32>(), any::<u8>(), any::<u8>()).prop_map(|(custom_mode, base, status)| {
            MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode,
                mavtype: MavType::MAV_TYPE_GCS,
                autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                base_mode: MavModeFlag::from_bits_truncate(base),
                system_status: if status % 2 == 0 {
                    MavState::MAV_STATE_ACTIVE
                } else {
                    MavState::MAV_STATE_STANDBY
                },
                mavlink_version: 3,
            })
        }),
        (prop::collection::vec(float(), 7), any::<u8>()).prop_map(|(p, which)| {
            MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                param1: p[0],
                param2: p[1],
                param3: p[2],
                param4: p[3],
                param5: p[4],
                param6: p[5],
                param7: p[6],
                command: match which % 3 {
                    0 => MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                    1 => MavCmd::MAV_CMD_DO_SET_MODE,
                    _ => MavCmd::MAV_CMD_REQUEST_MESSAGE,
                },
                target_system: 1,
                target_component: 1,
                confirmation: which,
            })
        }),
        (prop::collection::vec(float(), 8), any::<u8>()).prop_map(|(v, mask)| {
            MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
                time_boot_ms: 1,
                q: [v[0], v[1], v[2], v[3]],
                body_roll_rate: v[4],
                body_pitch_rate: v[5],
                body_yaw_rate: v[6],
                thrust: v[7],
                target_system: 1,
                target_component: 1,
                type_mask: AttitudeTargetTypemask::from_bits_truncate(mask),
                thrust_body: [0.0; 3],
            })
        }),
        (prop::collection::vec(float(), 4), any::<u16>()).prop_map(|(v, mask)| {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
                time_boot_ms: 1,
                x: v[0],
                y: v[1],
                z: v[2],
                yaw: v[3],
                type_mask: PositionTargetTypemask::from_bits_truncate(mask),
                target_system: 1,
                target_component: 1,
                coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
                ..Default::default()
            })
        }),
    ]
}

/// What happens to one frame on the way.
#[derive(Debug, Clone)]
enum Damage {
    None,
    FlipBit(usize, u8),
    Truncate(usize),
    Duplicate,
    GarbageBefore(Vec<u8>),
}

impl Damage {
    /// `frame` as it arrives; `false` if it was damaged.
    fn apply(&self, mut frame: Vec<u8>) -> (Vec<u8>, bool) {
        match self {
            Damage::None => return (frame, true),
            Damage::FlipBit(i, b) => {
                let i = i % frame.len();
                frame[i] ^= 1 << b;
            }
            Damage::Truncate(i) => frame.truncate(i % frame.len()),
            Damage::Duplicate => {
                let again = frame.clone();
                frame.extend(again);
            }
            Damage::GarbageBefore(g) => {
                let mut with = g.clone();
                with.extend(&frame);
                frame = with;
            }
        }
        (frame, false)
    }
}

fn damage() -> impl Strategy<Value = Damage> {
    prop_oneof![
        4 => Just(Damage::None),
        2 => (any::<usize>(), 0u8..8).prop_map(|(i, b)| Damage::FlipBit(i, b)),
        1 => any::<usize>().prop_map(Damage::Truncate),
        1 => Just(Damage::Duplicate),
        1 => prop::collection::vec(any::<u8>(), 1..40).prop_map(Damage::GarbageBefore),
    ]
}

fn map() -> ActuatorMap {
    ActuatorMap {
        law: ActuatorLaw::ThrustLinear,
        min_rotor_speed_rad_s: 100.0,
        max_rotor_speed_rad_s: 800.0,
    }
}

/// Parses `bytes` in chunks of `chunk`; returns the decoded messages and the statistics.
fn parse(bytes: &[u8], chunk: usize) -> (Vec<MavMessage>, LinkStats) {
    let (mut p, mut s) = (FrameParser::new(), LinkStats::default());
    let mut vehicle = Vehicle::new(
        1,
        1,
        ThrustMap {
            min_thrust_n: 0.5,
            max_thrust_n: 27.0,
        },
        1_000_000_000,
    );
    // The vehicle counts rejected values (a NaN quaternion, say) in its own statistics, so
    // that `s` holds what the parser saw.
    let mut vehicle_stats = LinkStats::default();
    let mut got = Vec::new();
    let mut now_ns = 1_000_000u64;
    for c in bytes.chunks(chunk.max(1)) {
        p.push(c, &mut s);
        while let Some(r) = p.next(&mut s) {
            if let MavMessage::HIL_ACTUATOR_CONTROLS(d) = &r.msg
                && let Ok(a) = decode_actuators(d, &map())
            {
                assert!(a.rotor_speed_rad_s.iter().all(|w| w.is_finite()));
            }
            now_ns += 2_000_000;
            let _answer = vehicle.handle(&r, now_ns, &mut vehicle_stats);
            match vehicle.update(now_ns) {
                Output::Target(t) => {
                    assert!(t.thrust_n.is_finite() && (0.5..=27.0).contains(&t.thrust_n));
                    assert!(t.attitude_wxyz.iter().all(|q| q.is_finite()), "{t:?}");
                }
                Output::Position(t) => assert!(format!("{t:?}").find("NaN").is_none(), "{t:?}"),
                Output::Idle | Output::Hold => {}
            }
            got.push(r.msg);
        }
    }
    p.end_of_input(&mut s);
    (got, s)
}

fn cases() -> u32 {
    std::env::var("QUADRIG_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2000)
}

#[test]
fn fuzz_mavlink_input() {
    let n = cases();
    let mut runner = TestRunner::new(Config {
        cases: n,
        failure_persistence: None,
        ..Config::default()
    });
    let strategy = (
        prop::collection::vec((message(), damage()), 1..12),
        1usize..300,
    );
    let result = runner.run(&strategy, |(frames, chunk)| {
        let mut enc = Encoder::new(1, 1);
        let mut bytes = Vec::new();
        let mut clean = true;
        for (msg, dmg) in &frames {
            let (f, intact) = dmg.apply(enc.encode(msg));
            clean &= intact;
            bytes.extend(f);
        }
        let (got, stats) = parse(&bytes, chunk);
        prop_assert_eq!(stats.bytes_rx, bytes.len() as u64);
        if clean {
            // Nothing damaged: every frame decodes, in order, equal to what was sent (NaN
            // fields compared bit for bit through their encoding).
            prop_assert_eq!(stats.errors(), 0);
            prop_assert_eq!(got.len(), frames.len());
            let mut a = Encoder::new(1, 1);
            let mut b = Encoder::new(1, 1);
            for (g, (m, _)) in got.iter().zip(&frames) {
                prop_assert_eq!(a.encode(g), b.encode(m));
            }
        }
        Ok(())
    });
    eprintln!("fuzz_mavlink_input: {n} inputs");
    if let Err(e) = result {
        panic!("{e}");
    }
}

/// What happens to one signed frame on the way: the damage above, or an attack on signing.
#[derive(Debug, Clone)]
enum Attack {
    Damage(Damage),
    /// The same message signed with another key.
    WrongKey,
    /// The same message unsigned.
    Unsigned,
    /// An earlier frame of the stream sent again, byte for byte.
    ReplayEarlier(usize),
    /// The frame's timestamp rewritten (bytes 1..7 of the signature block) to an earlier one.
    OlderTimestamp(u8),
}

fn attack() -> impl Strategy<Value = Attack> {
    prop_oneof![
        6 => damage().prop_map(Attack::Damage),
        1 => Just(Attack::WrongKey),
        1 => Just(Attack::Unsigned),
        1 => any::<usize>().prop_map(Attack::ReplayEarlier),
        1 => (1u8..255).prop_map(Attack::OlderTimestamp),
    ]
}

/// Signed input: a stream of frames signed with the link's key, each damaged or attacked, in
/// arbitrary chunks through a signing parser. The properties: never a panic; what is accepted
/// is a frame that was sent intact, each at most once and in order (sequence numbers strictly
/// increasing: no replay, no forgery, no altered frame gets through); every refused frame is
/// counted; an unattacked stream is accepted whole.
#[test]
fn fuzz_signed_mavlink_input() {
    use bridge::signing::SecretKey;
    const T0: u64 = 37_899_936_000_000;
    let n = cases();
    let key = SecretKey::new([0x42; 32]);
    let mut runner = TestRunner::new(Config {
        cases: n,
        failure_persistence: None,
        ..Config::default()
    });
    let strategy = (
        prop::collection::vec((message(), attack()), 1..12),
        1usize..300,
    );
    let result = runner.run(&strategy, |(frames, chunk)| {
        let mut enc = Encoder::signed(1, 1, key.clone(), 0);
        enc.set_clock(T0);
        let mut forger = Encoder::signed(1, 1, SecretKey::new([0x43; 32]), 0);
        forger.set_clock(T0 + 1_000);
        let mut plain = Encoder::new(1, 1);
        let mut sent: Vec<Vec<u8>> = Vec::new();
        let mut bytes = Vec::new();
        let mut clean = true;
        for (msg, att) in &frames {
            let mut f = enc.encode(msg);
            sent.push(f.clone());
            match att {
                Attack::Damage(d) => {
                    let (g, intact) = d.apply(f);
                    f = g;
                    clean &= intact;
                }
                Attack::WrongKey => {
                    f = forger.encode(msg);
                    clean = false;
                }
                Attack::Unsigned => {
                    f = plain.encode(msg);
                    clean = false;
                }
                Attack::ReplayEarlier(j) => {
                    f = sent[j % sent.len()].clone();
                    clean = false;
                }
                Attack::OlderTimestamp(d) => {
                    let at = f.len() - 12;
                    let mut ts = [0u8; 8];
                    ts[..6].copy_from_slice(&f[at..at + 6]);
                    let old = u64::from_le_bytes(ts).saturating_sub(u64::from(*d));
                    f[at..at + 6].copy_from_slice(&old.to_le_bytes()[..6]);
                    clean = false;
                }
            }
            bytes.extend(f);
        }
        let (mut p, mut s) = (FrameParser::signed(key.clone()), LinkStats::default());
        p.set_clock(T0);
        let mut got = Vec::new();
        for c in bytes.chunks(chunk) {
            p.push(c, &mut s);
            while let Some(r) = p.next(&mut s) {
                got.push(r);
            }
        }
        p.end_of_input(&mut s);
        prop_assert_eq!(s.bytes_rx, bytes.len() as u64);
        let mut last: Option<u8> = None;
        for r in &got {
            let seq = r.header.sequence;
            prop_assert!(last.is_none_or(|l| seq > l), "out of order or twice: {seq}");
            last = Some(seq);
            // the accepted message is the one sent with that sequence number, unaltered
            let mut a = Encoder::new(1, 1);
            let mut b = Encoder::new(1, 1);
            let (m, _) = &frames[usize::from(seq)];
            prop_assert_eq!(a.encode(&r.msg), b.encode(m));
        }
        prop_assert_eq!(s.signed_frames, got.len() as u64);
        if clean {
            prop_assert_eq!(s.errors(), 0);
            prop_assert_eq!(got.len(), frames.len());
        }
        Ok(())
    });
    eprintln!("fuzz_signed_mavlink_input: {n} inputs");
    if let Err(e) = result {
        panic!("{e}");
    }
}
