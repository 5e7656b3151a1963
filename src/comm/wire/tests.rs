use super::*;
use crate::comm::quant::Quantizer;
use crate::comm::testutil::{LSTM_PARAMS, lstm_message, lstm_tensors, rng};
use proptest::prelude::*;
use rand::Rng;

const CODINGS: [Coding; 3] = [Coding::RunLength, Coding::Entropy, Coding::FixedWidth];

fn roundtrip(m: &Message) {
    for c in CODINGS {
        let bytes = encode(m, c).unwrap();
        assert_eq!(decode(&bytes).as_ref(), Ok(m), "coding {c:?}");
        let h = peek(&bytes).unwrap();
        assert_eq!(h.parameters, m.parameters());
        assert_eq!(h.tensors, m.tensors.len());
        assert_eq!((h.sender, h.round, h.version), (m.sender, m.round, VERSION));
    }
}

fn levels_msg(n: u32, r: f32, levels: Vec<i32>) -> Message {
    let len = levels.len() as u32;
    Message {
        sender: 1,
        round: 2,
        tensors: vec![TensorMsg::quantized(
            vec![len],
            QuantizedTensor { n, r, levels },
        )],
    }
}

/// Random levels: a share `zero` of zeros, the rest uniform in -n..=n.
fn random_levels(seed: u64, len: usize, n: u32, zero: f64) -> Vec<i32> {
    let mut g = rng(seed);
    (0..len)
        .map(|_| {
            let u = (g.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
            if u < zero {
                0
            } else {
                (g.next_u64() % (2 * u64::from(n) + 1)) as i32 - n as i32
            }
        })
        .collect()
}

/// How [`shaped_levels`] draws the nonzero magnitudes.
#[derive(Debug, Clone, Copy)]
enum Mags {
    /// Uniform in 1..=n.
    Uniform,
    /// 1 + geometric with ratio `rho`, capped at n (like quantized
    /// Gaussians: most magnitudes small).
    Geometric(f64),
    /// Always n.
    Max,
}

/// Levels with a share `zero` of zeros (exactly none at 0.0) and random
/// signs, the magnitudes drawn by `mags`.
fn shaped_levels(seed: u64, len: usize, n: u32, zero: f64, mags: Mags) -> Vec<i32> {
    let mut g = rng(seed);
    let mut unit = move || (g.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
    (0..len)
        .map(|_| {
            if unit() < zero {
                return 0;
            }
            let mag = match mags {
                Mags::Uniform => 1 + ((unit() * f64::from(n)) as u32).min(n - 1),
                Mags::Geometric(rho) => {
                    let mut m = 1;
                    while m < n && unit() < rho {
                        m += 1;
                    }
                    m
                }
                Mags::Max => n,
            };
            if unit() < 0.5 {
                -(mag as i32)
            } else {
                mag as i32
            }
        })
        .collect()
}

fn arb_mags() -> impl Strategy<Value = Mags> {
    prop_oneof![
        Just(Mags::Uniform),
        (0.0f64..0.95).prop_map(Mags::Geometric),
        Just(Mags::Max),
    ]
}

#[test]
fn roundtrip_edge_cases() {
    roundtrip(&Message::default());
    roundtrip(&Message {
        sender: u32::MAX,
        round: u64::MAX,
        tensors: vec![
            TensorMsg::full(vec![], vec![f32::NAN]),
            TensorMsg::full(vec![0], vec![]),
            TensorMsg::full(vec![3, 0, 7], vec![]),
            TensorMsg::full(vec![2], vec![-0.0, f32::INFINITY]),
            TensorMsg::quantized(
                vec![0],
                QuantizedTensor {
                    n: 1,
                    r: 0.0,
                    levels: vec![],
                },
            ),
            TensorMsg::quantized(
                vec![1, 1, 1, 1, 1, 1, 1, 1],
                QuantizedTensor {
                    n: 5,
                    r: -0.0,
                    levels: vec![-5],
                },
            ),
        ],
    });
    for n in [1u32, 2, 3, 4, 7, 8, 255, 256, 257, 1000, 65_535, MAX_LEVELS] {
        for zero in [0.0, 0.8, 1.0] {
            for len in [1usize, 5, 300, 3000] {
                let l = random_levels(u64::from(n) + len as u64, len, n, zero);
                roundtrip(&levels_msg(n, 0.37, l));
            }
        }
        // Extremes only.
        let l: Vec<i32> = (0..200)
            .map(|i| if i % 2 == 0 { n as i32 } else { -(n as i32) })
            .collect();
        roundtrip(&levels_msg(n, f32::MAX, l));
    }
}

#[test]
fn fixed_width_size_is_exact() {
    let t = lstm_tensors(1, false);
    for n in [1u32, 2, 4, 8] {
        let m = lstm_message(&t, n, 2);
        let bytes = encode(&m, Coding::FixedWidth).unwrap();
        let w = u64::from(fixed_width_bits(n));
        // magic 2 + version 1 + sender 1 + round 2 + count 1 = 7; per
        // tensor: ndims 1 + dims (2+1 or 2) + kind 1 + n 1 + r 4.
        let header = 7 + 2 * 10 + 2 * 9;
        let payload: u64 = [16384u64, 16384, 256, 256]
            .iter()
            .map(|&c| (c * w).div_ceil(8))
            .sum();
        assert_eq!(bytes.len() as u64, header + payload, "n={n}");
    }
    assert_eq!(fixed_width_bits(1), 2);
    assert_eq!(fixed_width_bits(2), 3);
    assert_eq!(fixed_width_bits(4), 4);
    assert_eq!(fixed_width_bits(8), 5);
    assert_eq!(fixed_width_bits(MAX_LEVELS), 18);
}

#[test]
fn entropy_and_run_length_never_larger_than_fixed() {
    for n in [1u32, 2, 3, 8, 300, MAX_LEVELS] {
        for zero in [0.0, 0.5, 0.95, 1.0] {
            for len in [0usize, 1, 3, 17, 1000, 5000] {
                let m = levels_msg(n, 1.0, random_levels(9, len, n, zero));
                let f = encode(&m, Coding::FixedWidth).unwrap().len();
                for c in [Coding::Entropy, Coding::RunLength] {
                    let e = encode(&m, c).unwrap().len();
                    assert!(e <= f, "{c:?} n={n} zero={zero} len={len}: {e} > {f}");
                }
            }
        }
    }
}

/// Bits per parameter of a QMACACC(n) LSTM-layer message.
fn bits_per_param(tensors: &[Vec<f32>], n: u32, coding: Coding, seed: u64) -> f64 {
    let m = lstm_message(tensors, n, seed);
    assert_eq!(m.parameters(), LSTM_PARAMS as u64);
    let bytes = encode(&m, coding).unwrap();
    assert_eq!(decode(&bytes).as_ref(), Ok(&m));
    bytes.len() as f64 * 8.0 / LSTM_PARAMS as f64
}

#[test]
fn qmacacc1_meets_the_bit_budget() {
    for ortho in [false, true] {
        for seed in 0..3 {
            let t = lstm_tensors(seed, ortho);
            let e = bits_per_param(&t, 1, Coding::Entropy, seed);
            assert!(e <= 1.6, "ortho={ortho}: {e} bits/param");
            // The default coding, headers included.
            let rl = bits_per_param(&t, 1, Coding::RunLength, seed);
            assert!(rl <= 1.0, "ortho={ortho}: {rl} bits/param");
            assert_eq!(Coding::default(), Coding::RunLength);
            let f = bits_per_param(&t, 1, Coding::FixedWidth, seed);
            assert!(f > 2.0 && f < 2.02, "{f}");
            // Full precision is 32 bits plus headers.
            let full = bits_per_param(&t, 0, Coding::Entropy, seed);
            assert!(full > 32.0 && full < 32.02, "{full}");
        }
    }
}

#[test]
fn every_truncation_is_an_error() {
    let t = lstm_tensors(4, false);
    let mut msgs = vec![levels_msg(3, 0.5, random_levels(1, 50, 3, 0.7))];
    let mut small = lstm_message(&t, 2, 1);
    for tm in &mut small.tensors {
        // Keep the exhaustive loop quick: shrink to 40 parameters.
        if let Payload::Quantized(q) = &mut tm.payload {
            q.levels.truncate(40);
        }
        tm.shape = vec![40];
    }
    msgs.push(small);
    msgs.push(Message {
        sender: 7,
        round: 300,
        tensors: vec![TensorMsg::full(vec![2, 3], vec![1.5; 6])],
    });
    for m in &msgs {
        for c in CODINGS {
            let bytes = encode(m, c).unwrap();
            for cut in 0..bytes.len() {
                assert!(
                    decode(&bytes[..cut]).is_err(),
                    "cut {cut} of {}",
                    bytes.len()
                );
                assert!(peek(&bytes[..cut]).is_err());
            }
            let mut longer = bytes.clone();
            longer.push(0);
            assert_eq!(decode(&longer), Err(WireError::TrailingBytes { count: 1 }));
        }
    }
    // The full LSTM message: every truncation (peek for all, decode sampled).
    for (n, c) in [
        (1, Coding::Entropy),
        (1, Coding::RunLength),
        (4, Coding::RunLength),
    ] {
        let m = lstm_message(&t, n, 3);
        let bytes = encode(&m, c).unwrap();
        for cut in 0..bytes.len() {
            assert!(peek(&bytes[..cut]).is_err());
            if cut % 97 == 0 || cut + 8 > bytes.len() {
                assert!(decode(&bytes[..cut]).is_err());
            }
        }
    }
}

/// Hand-built message bytes: header then one tensor with the given dims.
fn handmade(dims: &[u64], kind: u8, tail: &[u8]) -> Vec<u8> {
    let mut b = vec![b'M', b'Q', VERSION, 0, 0, 1];
    put_varint(&mut b, dims.len() as u64);
    for &d in dims {
        put_varint(&mut b, d);
    }
    b.push(kind);
    b.extend_from_slice(tail);
    b
}

#[test]
fn huge_declared_shapes_are_rejected_before_allocating() {
    // 2^40 elements in a ~50-byte message.
    let mut tail = vec![1, 0, 0, 0x80, 0x3f, 30, 0, 0, 0];
    tail.extend_from_slice(&[0u8; 30]);
    let b = handmade(&[1 << 20, 1 << 20], KIND_RANGE, &tail);
    assert!(b.len() < 60);
    assert!(matches!(
        decode(&b),
        Err(WireError::LimitExceeded {
            what: "message elements",
            ..
        })
    ));
    // Even with no element limit, the payload length bounds the count.
    let unlimited = DecodeLimits {
        max_elements: usize::MAX,
        ..DecodeLimits::default()
    };
    let mut m = Message::default();
    assert_eq!(
        decode_with_limits(&b, &unlimited, &mut m),
        Err(WireError::CorruptPayload { tensor: 0 })
    );
    for kind in [KIND_F32, KIND_FIXED] {
        let b = handmade(&[1 << 20, 1 << 20], kind, &tail);
        assert!(matches!(
            decode_with_limits(&b, &unlimited, &mut m),
            Err(WireError::Truncated { .. })
        ));
    }
    // A dimension above u32::MAX, too many dims, too many tensors.
    let b = handmade(&[1 << 33], KIND_F32, &[]);
    assert!(matches!(
        decode(&b),
        Err(WireError::LimitExceeded {
            what: "dimension",
            ..
        })
    ));
    let b = handmade(&[1; 9], KIND_F32, &[0; 4]);
    assert!(matches!(decode(&b), Err(WireError::LimitExceeded { .. })));
    let mut b = vec![b'M', b'Q', VERSION, 0, 0];
    put_varint(&mut b, 1 << 40);
    assert!(matches!(decode(&b), Err(WireError::LimitExceeded { .. })));
    let mut b = vec![b'M', b'Q', VERSION, 0, 0];
    put_varint(&mut b, 1000);
    b.extend_from_slice(&[0; 20]);
    assert!(matches!(decode(&b), Err(WireError::Truncated { .. })));
}

#[test]
fn specific_errors() {
    assert!(matches!(decode(&[]), Err(WireError::Truncated { .. })));
    assert_eq!(decode(b"XQ\x01"), Err(WireError::BadMagic));
    assert_eq!(
        decode(b"MQ\x02\0\0\0"),
        Err(WireError::UnsupportedVersion(2))
    );
    // Non-canonical and overlong varints.
    assert!(matches!(
        decode(b"MQ\x01\x80\x00\0\0"),
        Err(WireError::BadVarint { .. })
    ));
    let mut b = b"MQ\x01\0".to_vec();
    b.extend_from_slice(&[0xFF; 10]);
    b.push(0);
    assert!(matches!(decode(&b), Err(WireError::BadVarint { .. })));
    // Sender above u32::MAX.
    let mut b = b"MQ\x01".to_vec();
    put_varint(&mut b, 1 << 32);
    b.extend_from_slice(&[0, 0]);
    assert!(matches!(
        decode(&b),
        Err(WireError::LimitExceeded { what: "sender", .. })
    ));
    // Unknown kind, bad n, bad r.
    assert_eq!(
        decode(&handmade(&[0], 9, &[])),
        Err(WireError::UnknownKind { tensor: 0, kind: 9 })
    );
    assert!(matches!(
        decode(&handmade(&[0], KIND_FIXED, &[0, 0, 0, 0, 0])),
        Err(WireError::BadLevels { n: 0, .. })
    ));
    let mut tail = vec![0x81, 0x80, 0x04]; // n = 65537
    tail.extend_from_slice(&0f32.to_le_bytes());
    assert!(matches!(
        decode(&handmade(&[0], KIND_FIXED, &tail)),
        Err(WireError::BadLevels { n: 65537, .. })
    ));
    for bad in [f32::NAN, -1.0, f32::INFINITY] {
        let mut tail = vec![1];
        tail.extend_from_slice(&bad.to_le_bytes());
        assert!(matches!(
            decode(&handmade(&[0], KIND_FIXED, &tail)),
            Err(WireError::BadRange { .. })
        ));
    }
    // Fixed width, n = 1: level code 3 is invalid; padding must be zero.
    let mut tail = vec![1];
    tail.extend_from_slice(&1f32.to_le_bytes());
    let mut t1 = tail.clone();
    t1.push(0b11);
    assert_eq!(
        decode(&handmade(&[1], KIND_FIXED, &t1)),
        Err(WireError::LevelOutOfRange {
            tensor: 0,
            index: 0
        })
    );
    let mut t2 = tail.clone();
    t2.push(0b0100_0001);
    assert_eq!(
        decode(&handmade(&[1], KIND_FIXED, &t2)),
        Err(WireError::NonZeroPadding { tensor: 0 })
    );
    // Encode-side validation.
    let bad_shape = Message {
        tensors: vec![TensorMsg::full(vec![2, 2], vec![0.0; 3])],
        ..Message::default()
    };
    assert!(matches!(
        encode(&bad_shape, Coding::Entropy),
        Err(WireError::ShapeMismatch {
            numel: 4,
            len: 3,
            ..
        })
    ));
    let bad_level = levels_msg(2, 1.0, vec![3]);
    assert!(matches!(
        encode(&bad_level, Coding::Entropy),
        Err(WireError::InvalidTensor { .. })
    ));
    let mut out = vec![1, 2, 3];
    assert!(encode_into(&bad_level, Coding::Entropy, &mut out).is_err());
    assert!(out.is_empty());
}

#[test]
fn corrupt_entropy_payloads_are_detected_or_consistent() {
    let m = levels_msg(4, 1.0, random_levels(5, 2000, 4, 0.8));
    let bytes = encode(&m, Coding::Entropy).unwrap();
    let mut g = rng(77);
    let mut detected = 0;
    for _ in 0..2000 {
        let mut b = bytes.clone();
        let i = 20 + (g.next_u64() as usize) % (b.len() - 20);
        b[i] ^= 1 << (g.next_u32() % 8);
        match decode(&b) {
            Err(_) => detected += 1,
            Ok(d) => assert_eq!(decode(&encode(&d, Coding::Entropy).unwrap()), Ok(d)),
        }
    }
    // Most single-bit flips in the coded stream break exact consumption or
    // the range invariant.
    assert!(detected > 1000, "{detected}");
}

#[test]
fn decode_into_reuses_buffers() {
    let t = lstm_tensors(2, false);
    let mut m = Message::default();
    for (n, c) in [
        (1u32, Coding::Entropy),
        (0, Coding::RunLength),
        (4, Coding::RunLength),
    ]
    .into_iter()
    .cycle()
    .take(7)
    {
        let src = lstm_message(&t, n, u64::from(n));
        let bytes = encode(&src, c).unwrap();
        decode_into(&bytes, &mut m).unwrap();
        assert_eq!(m, src);
    }
    let small = levels_msg(2, 1.0, vec![1, 0, -2]);
    decode_into(&encode(&small, Coding::Entropy).unwrap(), &mut m).unwrap();
    assert_eq!(m, small);
}

fn arb_tensor(max_dim: u32) -> impl Strategy<Value = TensorMsg> {
    (
        prop::collection::vec(0u32..max_dim, 0..4),
        any::<bool>(),
        any::<u64>(),
    )
        .prop_flat_map(|(shape, full, seed)| {
            let numel: usize = shape.iter().map(|&d| d as usize).product();
            let n = prop_oneof![1u32..=4, 5u32..=300, Just(65_535u32), Just(MAX_LEVELS)];
            (
                Just(shape),
                Just(full),
                prop::collection::vec(any::<u32>().prop_map(f32::from_bits), numel),
                n,
                prop_oneof![Just(0.0f32), 0.0f32..1e30],
                prop_oneof![Just(0.0f64), Just(1.0f64), 0.0f64..=1.0],
                prop::option::of(arb_mags()),
                Just(seed),
            )
        })
        .prop_map(|(shape, full, values, n, r, zero, mags, seed)| {
            let payload = if full {
                Payload::Full(values)
            } else {
                let len = values.len();
                Payload::Quantized(QuantizedTensor {
                    n,
                    r,
                    levels: match mags {
                        None => random_levels(seed, len, n, zero),
                        Some(mags) => shaped_levels(seed, len, n, zero, mags),
                    },
                })
            };
            TensorMsg { shape, payload }
        })
}

fn arb_message() -> impl Strategy<Value = Message> {
    (
        any::<u32>(),
        any::<u64>(),
        prop::collection::vec(arb_tensor(7), 0..5),
        prop::collection::vec(arb_tensor(70), 0..2),
    )
        .prop_map(|(sender, round, mut a, b)| {
            a.extend(b);
            Message {
                sender,
                round,
                tensors: a,
            }
        })
}

proptest! {
    #[test]
    fn prop_roundtrip(m in arb_message()) {
        for c in CODINGS {
            let bytes = encode(&m, c).unwrap();
            prop_assert_eq!(decode(&bytes), Ok(m.clone()));
            prop_assert_eq!(peek(&bytes).unwrap().parameters, m.parameters());
        }
    }

    #[test]
    fn prop_quantizer_output_roundtrips(
        x in prop::collection::vec(-10.0f32..10.0, 0..500),
        n in 1u32..=20,
        seed in any::<u64>(),
    ) {
        let q = Quantizer::new(n).unwrap().quantize(&x, &mut rng(seed)).unwrap();
        let m = Message { sender: 0, round: 0, tensors: vec![TensorMsg::quantized(vec![x.len() as u32], q)] };
        for c in CODINGS {
            prop_assert_eq!(decode(&encode(&m, c).unwrap()), Ok(m.clone()));
        }
    }

    #[test]
    fn prop_truncations_fail(m in arb_message(), cut in any::<prop::sample::Index>()) {
        for c in CODINGS {
            let bytes = encode(&m, c).unwrap();
            let k = cut.index(bytes.len());
            prop_assert!(decode(&bytes[..k]).is_err());
            prop_assert!(peek(&bytes[..k]).is_err());
        }
    }

    #[test]
    fn prop_mutations_never_panic(
        m in arb_message(),
        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..4),
    ) {
        for c in CODINGS {
            let mut bytes = encode(&m, c).unwrap();
            for &(i, v) in &edits {
                let k = i.index(bytes.len());
                bytes[k] = v;
            }
            if let Ok(d) = decode(&bytes) {
                prop_assert!(peek(&bytes).is_ok());
                prop_assert_eq!(decode(&encode(&d, c).unwrap()), Ok(d));
            }
            let _ = peek(&bytes);
        }
    }
}

/// `decode_frame_into` agrees with `decode`: the same error, or the same
/// message (full-precision values read from the bytes).
fn frame_agrees(bytes: &[u8], frame: &mut Frame) -> Result<(), TestCaseError> {
    let res = decode_frame_into(bytes, frame);
    match decode(bytes) {
        Err(e) => {
            prop_assert_eq!(res, Err(e));
            prop_assert!(frame.tensors().is_empty());
        }
        Ok(m) => {
            prop_assert_eq!(res, Ok(()));
            prop_assert_eq!((frame.sender, frame.round), (m.sender, m.round));
            prop_assert_eq!(frame.tensors().len(), m.tensors.len());
            for (f, t) in frame.tensors().iter().zip(&m.tensors) {
                prop_assert_eq!(&f.shape, &t.shape);
                let p = match &f.payload {
                    FramePayload::Full(r) => Payload::Full(f32_values(&bytes[r.clone()]).collect()),
                    FramePayload::Quantized(q) => Payload::Quantized(q.clone()),
                };
                prop_assert_eq!(&p, &t.payload);
            }
        }
    }
    Ok(())
}

proptest! {
    #[test]
    fn prop_frame_decode_matches_decode(
        m in arb_message(),
        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..3),
        cut in any::<prop::sample::Index>(),
    ) {
        // One frame reused over all cases, as a receiver does.
        let mut frame = Frame::default();
        for c in CODINGS {
            let mut bytes = encode(&m, c).unwrap();
            frame_agrees(&bytes, &mut frame)?;
            let k = cut.index(bytes.len());
            frame_agrees(&bytes[..k], &mut frame)?;
            for &(i, v) in &edits {
                let k = i.index(bytes.len());
                bytes[k] = v;
            }
            frame_agrees(&bytes, &mut frame)?;
        }
    }
}

#[test]
fn parts_encode_like_the_message() {
    let x = lstm_tensors(3, false);
    let mut a = Vec::new();
    let mut b = Vec::new();
    for (c, n) in CODINGS.into_iter().flat_map(|c| [(c, 0), (c, 1), (c, 7)]) {
        let m = lstm_message(&x, n, 9);
        encode_into(&m, c, &mut a).unwrap();
        encode_parts_into(
            m.sender,
            m.round,
            m.tensors.len(),
            |i| (m.tensors[i].shape.as_slice(), m.tensors[i].payload.as_ref()),
            c,
            &mut b,
        )
        .unwrap();
        assert_eq!(a, b);
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(3000))]
    #[test]
    fn prop_random_bytes_never_panic(mut b in prop::collection::vec(any::<u8>(), 0..200), valid_head in any::<bool>()) {
        if valid_head && b.len() >= 3 {
            b[..3].copy_from_slice(&[b'M', b'Q', VERSION]);
        }
        match decode(&b) {
            Ok(d) => {
                prop_assert!(peek(&b).is_ok());
                for c in CODINGS {
                    prop_assert_eq!(decode(&encode(&d, c).unwrap()), Ok(d.clone()));
                }
            }
            Err(_) => prop_assert!(decode(&b).is_err()),
        }
    }
}

/// Measurement: `cargo test --release bits_and_throughput -- --ignored --nocapture`.
#[test]
#[ignore = "measurement, prints a table"]
fn bits_and_throughput() {
    use std::time::Instant;
    println!("bits/parameter, 33,280-parameter LSTM message incl. headers (mean of 5 seeds)");
    println!(
        "{:>6} {:>3} {:>9} {:>9} {:>9} {:>10} {:>8}",
        "values", "n", "runlength", "entropy", "fixed", "log2(2n+1)", "H(lvl)"
    );
    for ortho in [false, true] {
        for n in [1u32, 2, 3, 4, 8, 16] {
            let (mut rl, mut e, mut f, mut h) = (0.0, 0.0, 0.0, 0.0);
            for seed in 0..5 {
                let t = lstm_tensors(100 + seed, ortho);
                rl += bits_per_param(&t, n, Coding::RunLength, seed) / 5.0;
                e += bits_per_param(&t, n, Coding::Entropy, seed) / 5.0;
                f += bits_per_param(&t, n, Coding::FixedWidth, seed) / 5.0;
                h += level_entropy(&lstm_message(&t, n, seed)) / 5.0;
            }
            let name = if ortho { "ortho" } else { "gauss" };
            println!(
                "{name:>6} {n:>3} {rl:>9.4} {e:>9.4} {f:>9.4} {:>10.4} {h:>8.4}",
                f64::from(2 * n + 1).log2()
            );
        }
    }
    let t = lstm_tensors(7, false);
    let raw_mb = (LSTM_PARAMS * 4) as f64 / 1e6;
    println!(
        "\nthroughput, MB/s of f32 parameter data and ns/parameter \
         (median of 15 runs x 20 reps; timings on a shared machine are noisy)"
    );
    println!(
        "{:>3} {:>10} {:>9} {:>9} {:>9} {:>8} {:>8}",
        "n", "coding", "quantize", "encode", "decode", "enc ns/p", "dec ns/p"
    );
    // Median seconds per call.
    let time = |f: &mut dyn FnMut()| -> f64 {
        let mut v: Vec<f64> = (0..15)
            .map(|_| {
                let s = Instant::now();
                for _ in 0..20 {
                    f();
                }
                s.elapsed().as_secs_f64() / 20.0
            })
            .collect();
        v.sort_by(f64::total_cmp);
        v[7]
    };
    let ns = |s: f64| s * 1e9 / LSTM_PARAMS as f64;
    for n in [0u32, 1, 2, 4, 8] {
        for c in CODINGS {
            if n == 0 && c != Coding::RunLength {
                continue;
            }
            let m = lstm_message(&t, n, 1);
            let mut buf = Vec::new();
            let mut qm = m.clone();
            let mut g = rng(3);
            let quant = if n == 0 {
                f64::NAN
            } else {
                let qz = Quantizer::new(n).unwrap();
                raw_mb
                    / time(&mut || {
                        for (tm, x) in qm.tensors.iter_mut().zip(&t) {
                            if let Payload::Quantized(q) = &mut tm.payload {
                                qz.quantize_into(x, &mut g, q).unwrap();
                            }
                        }
                    })
            };
            let enc = time(&mut || {
                encode_into(&m, c, &mut buf).unwrap();
            });
            encode_into(&m, c, &mut buf).unwrap();
            let mut out = Message::default();
            let dec = time(&mut || {
                decode_into(&buf, &mut out).unwrap();
            });
            assert_eq!(out, m);
            println!(
                "{n:>3} {:>10} {quant:>9.1} {:>9.1} {:>9.1} {:>8.3} {:>8.3}",
                format!("{c:?}"),
                raw_mb / enc,
                raw_mb / dec,
                ns(enc),
                ns(dec)
            );
        }
    }
}

/// Empirical entropy of the level distribution (bits/parameter), pooled.
fn level_entropy(m: &Message) -> f64 {
    let mut counts = std::collections::HashMap::new();
    let mut total = 0usize;
    for t in &m.tensors {
        if let Payload::Quantized(q) = &t.payload {
            for &l in &q.levels {
                *counts.entry(l).or_insert(0usize) += 1;
                total += 1;
            }
        }
    }
    counts
        .values()
        .map(|&c| {
            let p = c as f64 / total as f64;
            -p * p.log2()
        })
        .sum()
}

// ------------------------------------------------ run-length coding (kind 3)

/// Bit-by-bit reference of the kind-3 payload for `plan`, straight from the
/// format description in `comm/runs.rs` (independent of the word-at-a-time
/// encoder). Panics if `plan`'s event counts do not fit the levels.
fn reference_runs(levels: &[i32], n: u32, plan: &Plan) -> Vec<u8> {
    fn put(bits: &mut Vec<bool>, v: u64, w: u32) {
        bits.extend((0..w).map(|i| v >> i & 1 == 1));
    }
    fn rice(bits: &mut Vec<bool>, vals: &[u64], k: u32) {
        for &v in vals {
            put(bits, v & ((1 << k) - 1), k);
        }
        for &v in vals {
            bits.extend(std::iter::repeat_n(false, (v >> k) as usize));
            bits.push(true);
        }
    }
    let mut bits = Vec::new();
    let l1 = plan.layer[0];
    if l1.zeros {
        bits.extend(levels.iter().filter(|&&l| l != 0).map(|&l| l < 0));
    }
    let mut seq: Vec<usize> = (0..levels.len()).collect();
    for j in 1..=plan.layers {
        let layer = plan.layer[j - 1];
        let flag = |i: usize| levels[i].unsigned_abs() >= j as u32;
        let (mut gaps, mut signs, mut run) = (Vec::new(), Vec::new(), 0u64);
        for &i in &seq {
            if flag(i) != layer.zeros {
                gaps.push(run);
                signs.push(levels[i] < 0);
                run = 0;
            } else {
                run += 1;
            }
        }
        assert_eq!(gaps.len() as u64, layer.events, "layer {j}");
        if j == 1 && !layer.zeros {
            // Fields: the sign, then the gap's low bits.
            for (&g, &s) in gaps.iter().zip(&signs) {
                bits.push(s);
                put(&mut bits, g & ((1 << layer.k) - 1), layer.k);
            }
            let q: Vec<u64> = gaps.iter().map(|&g| (g >> layer.k) << layer.k).collect();
            for &v in &q {
                bits.extend(std::iter::repeat_n(false, (v >> layer.k) as usize));
                bits.push(true);
            }
        } else {
            rice(&mut bits, &gaps, layer.k);
        }
        seq.retain(|&i| flag(i));
    }
    if (plan.layers as u32) < n {
        let vals: Vec<u64> = seq
            .iter()
            .map(|&i| u64::from(levels[i].unsigned_abs()) - plan.layers as u64)
            .collect();
        rice(&mut bits, &vals, plan.rem_k);
    }
    bits.chunks(8)
        .map(|c| c.iter().enumerate().map(|(i, &b)| u8::from(b) << i).sum())
        .collect()
}

/// A one-tensor message of kind 3, `[numel]`-shaped, by hand.
fn runs_message(numel: u64, n: u32, plan: &Plan, data: &[u8]) -> Vec<u8> {
    runs_message_raw(numel, n, plan.layers as u8, plan, data)
}

/// [`runs_message`] with the given layer-count byte (the layers written
/// are still `plan.layers`).
fn runs_message_raw(numel: u64, n: u32, layers: u8, plan: &Plan, data: &[u8]) -> Vec<u8> {
    let mut tail = Vec::new();
    put_varint(&mut tail, u64::from(n));
    tail.extend_from_slice(&0.5f32.to_le_bytes());
    tail.push(layers);
    for l in &plan.layer[..plan.layers] {
        tail.push(((l.k << 1) | u32::from(l.zeros)) as u8);
        put_varint(&mut tail, l.events);
    }
    if (plan.layers as u32) < n {
        tail.push(plan.rem_k as u8);
    }
    put_varint(&mut tail, data.len() as u64);
    tail.extend_from_slice(data);
    handmade(&[numel], KIND_RUNS, &tail)
}

/// The plan and payload of every kind-3 tensor of an encoded message.
fn runs_bodies(bytes: &[u8]) -> Vec<(usize, Plan, Vec<u8>)> {
    let (mut p, _, _, _, count) = Parser::header(bytes, &DecodeLimits::default()).unwrap();
    (0..count)
        .filter_map(|ti| match p.tensor(ti).unwrap().body {
            Body::Runs { plan, data, .. } => Some((ti, plan, data.to_vec())),
            _ => None,
        })
        .collect()
}

/// The plan with the events of `levels` for the given shape (layers,
/// polarities, Rice parameters).
fn plan_for(levels: &[i32], layers: usize, zeros: &[bool], ks: &[u32], rem_k: u32) -> Plan {
    let mut plan = Plan {
        layers,
        rem_k,
        ..Plan::default()
    };
    for j in 1..=layers {
        let m = levels
            .iter()
            .filter(|l| l.unsigned_abs() >= j as u32 - 1)
            .count();
        let e = levels
            .iter()
            .filter(|l| l.unsigned_abs() >= j as u32)
            .count();
        let z = zeros[j - 1];
        plan.layer[j - 1] = Layer {
            k: ks[j - 1],
            zeros: z,
            events: if z { m - e } else { e } as u64,
        };
    }
    plan
}

#[test]
fn run_length_payload_matches_the_reference_bit_layout() {
    let mut checked = [0usize; MAX_RUN_LAYERS + 1];
    let mut with_rem = 0;
    let mut seed = 0;
    for n in [1u32, 2, 3, 4, 5, 8, 16, 300, MAX_LEVELS] {
        for zero in [0.0, 0.3, 0.7, 0.97, 0.999] {
            for mags in [
                Mags::Uniform,
                Mags::Geometric(0.3),
                Mags::Geometric(0.7),
                Mags::Max,
            ] {
                for len in [200usize, 1000, 4099] {
                    seed += 1;
                    let levels = shaped_levels(seed, len, n, zero, mags);
                    let m = levels_msg(n, 1.0, levels.clone());
                    let bytes = encode(&m, Coding::RunLength).unwrap();
                    assert_eq!(decode(&bytes).as_ref(), Ok(&m));
                    for (_, plan, data) in runs_bodies(&bytes) {
                        assert_eq!(data, reference_runs(&levels, n, &plan), "n={n} {plan:?}");
                        checked[plan.layers] += 1;
                        with_rem += usize::from(plan.has_remainder(n));
                    }
                }
            }
        }
    }
    // Every number of layers and the remainder got exercised.
    assert!(checked[1..].iter().all(|&c| c > 0), "{checked:?}");
    assert!(with_rem > 20, "{with_rem}");
    // The LSTM messages are kind 3 throughout.
    for n in [1u32, 2, 4, 8] {
        let m = lstm_message(&lstm_tensors(3, false), n, 1);
        let bytes = encode(&m, Coding::RunLength).unwrap();
        assert_eq!(runs_bodies(&bytes).len(), 4, "n={n}");
    }
}

#[test]
fn run_length_decoder_accepts_every_valid_plan() {
    // Plans the encoder would not choose: every polarity, number of layers
    // and (also large) Rice parameter.
    let mut g = rng(11);
    for case in 0..3000u64 {
        let n = [1u32, 2, 3, 4, 6, 9, 100, MAX_LEVELS][(case % 8) as usize];
        let len = [0usize, 1, 2, 63, 64, 65, 130, 700][(case / 8 % 8) as usize];
        let zero = [0.0, 0.5, 0.9, 1.0][(case / 64 % 4) as usize];
        let mags = [Mags::Uniform, Mags::Geometric(0.5), Mags::Max][(case % 3) as usize];
        let levels = shaped_levels(case, len, n, zero, mags);
        let layers = 1 + (g.next_u32() as usize) % (n as usize).min(MAX_RUN_LAYERS);
        let big = |g: &mut rand_xoshiro::Xoshiro256PlusPlus| {
            if g.next_u32().is_multiple_of(8) {
                g.next_u32() % 32
            } else {
                g.next_u32() % 5
            }
        };
        let zeros: Vec<bool> = (0..layers)
            .map(|_| g.next_u32().is_multiple_of(2))
            .collect();
        let ks: Vec<u32> = (0..layers).map(|_| big(&mut g)).collect();
        let plan = plan_for(&levels, layers, &zeros, &ks, big(&mut g));
        let data = reference_runs(&levels, n, &plan);
        let bytes = runs_message(len as u64, n, &plan, &data);
        let mut m = levels_msg(n, 0.5, levels);
        m.sender = 0;
        m.round = 0;
        assert_eq!(decode(&bytes), Ok(m), "case {case}: {plan:?}");
        assert_eq!(peek(&bytes).unwrap().parameters, len as u64);
    }
}

#[test]
fn run_length_specific_errors() {
    let corrupt = Some(WireError::CorruptPayload { tensor: 0 });
    let levels = vec![0, 2, 0, 0, -1, 0, 3, 0, 0, 0];
    let n = 3;
    // 17 payload bits: 7 of padding.
    let good = plan_for(&levels, 2, &[false, false], &[1, 0], 1);
    let data = reference_runs(&levels, n, &good);
    assert_eq!(data.len(), 3);
    assert_eq!(
        decode(&runs_message(10, n, &good, &data)).map(|m| m.parameters()),
        Ok(10)
    );
    // Header: no layers, too many for n or at all, k above 31.
    for layers in [0, 4, 5, 255] {
        let b = runs_message_raw(10, n, layers, &good, &data);
        assert_eq!(decode(&b).err(), corrupt, "{layers}");
    }
    let mut p = good;
    p.layer[0].k = 32;
    assert_eq!(decode(&runs_message(10, n, &p, &data)).err(), corrupt);
    let mut p = good;
    p.rem_k = 32;
    assert_eq!(decode(&runs_message(10, 4, &p, &data)).err(), corrupt);
    // More events than elements; more bits declared than the payload has.
    let mut p = good;
    p.layer[0].events = 11;
    assert_eq!(decode(&runs_message(10, n, &p, &data)).err(), corrupt);
    let mut p = good;
    p.layer[1].events = 4; // only 3 nonzeros
    assert_eq!(decode(&runs_message(10, n, &p, &data)).err(), corrupt);
    let mut p = good;
    p.layer[0].k = 20;
    assert_eq!(decode(&runs_message(10, n, &p, &data)).err(), corrupt);
    // A run length that overruns the tensor: one event after 12 zeros.
    let p = Plan {
        layers: 1,
        layer: [Layer {
            k: 0,
            zeros: false,
            events: 1,
        }; MAX_RUN_LAYERS],
        rem_k: 0,
    };
    let over = [0u8, 0b0010_0000]; // sign 0, then 12 zeros and a one
    assert_eq!(decode(&runs_message(10, 1, &p, &over)).err(), corrupt);
    assert!(decode(&runs_message(13, 1, &p, &over)).is_ok());
    // An unterminated unary section.
    assert_eq!(decode(&runs_message(10, 1, &p, &[0, 0, 0])).err(), corrupt);
    // Nonzero padding, and a byte too many.
    let mut d = data.clone();
    *d.last_mut().unwrap() |= 0x80;
    assert_eq!(decode(&runs_message(10, n, &good, &d)).err(), corrupt);
    let mut d = data.clone();
    d.push(0);
    assert_eq!(decode(&runs_message(10, n, &good, &d)).err(), corrupt);
    // A remainder value above n - L: |level| = 3 + 1 with n = 3, L = 2.
    let hi = vec![0, 2, 0, 0, -1, 0, 4, 0, 0, 0];
    let p = plan_for(&hi, 2, &[false, false], &[1, 0], 0);
    assert_eq!(
        decode(&runs_message(10, n, &p, &reference_runs(&hi, 4, &p))),
        Err(WireError::LevelOutOfRange {
            tensor: 0,
            index: 6
        })
    );
    // Empty tensors with any number of layers decode to empty levels.
    for layers in 1..=MAX_RUN_LAYERS {
        let p = plan_for(&[], layers, &[true; 4], &[3; 4], 5);
        let m = decode(&runs_message(0, 8, &p, &[])).unwrap();
        assert_eq!(m.parameters(), 0);
    }
    // The density bound: 2^20 zeros in a few bytes, also without limits.
    let p = plan_for(&[], 1, &[false], &[0], 0);
    let b = runs_message(1 << 20, 1, &p, &[]);
    assert_eq!(decode(&b).err(), corrupt);
    let unlimited = DecodeLimits {
        max_elements: usize::MAX,
        ..DecodeLimits::default()
    };
    assert_eq!(
        decode_with_limits(&b, &unlimited, &mut Message::default()).err(),
        corrupt
    );
    assert_eq!(peek(&b).err(), corrupt);
    // ... and the encoder keeps to it: a long all-zero tensor goes to the
    // range coder, which codes it in a few hundred bytes.
    let zeros = levels_msg(1, 0.0, vec![0; 1 << 20]);
    let bytes = encode(&zeros, Coding::RunLength).unwrap();
    assert!(runs_bodies(&bytes).is_empty());
    assert!(bytes.len() < 2000, "{}", bytes.len());
    assert_eq!(decode(&bytes), Ok(zeros));
    // Short all-zero tensors are kind 3 with an empty payload.
    let zeros = levels_msg(1, 0.0, vec![0; 3000]);
    let bytes = encode(&zeros, Coding::RunLength).unwrap();
    assert_eq!(runs_bodies(&bytes)[0].2, Vec::<u8>::new());
    assert_eq!(decode(&bytes), Ok(zeros));
}

#[test]
fn corrupt_run_length_payloads_are_detected_or_consistent() {
    let t = lstm_tensors(5, false);
    for n in [1u32, 3, 8] {
        let m = lstm_message(&t, n, 2);
        let bytes = encode(&m, Coding::RunLength).unwrap();
        let mut g = rng(78);
        let mut detected = 0;
        for _ in 0..1000 {
            let mut b = bytes.clone();
            let i = (g.next_u64() as usize) % b.len();
            b[i] ^= 1 << (g.next_u32() % 8);
            match decode(&b) {
                Err(_) => detected += 1,
                Ok(d) => {
                    assert!(peek(&b).is_ok());
                    assert_eq!(decode(&encode(&d, Coding::RunLength).unwrap()), Ok(d));
                }
            }
        }
        // A flipped unary bit shifts the section boundaries: usually caught.
        assert!(detected > 300, "n={n}: {detected}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]
    /// Arbitrary kind-3 headers over random payload bytes: a typed error or
    /// a message that round-trips, never a panic.
    #[test]
    fn prop_run_length_headers_never_panic(
        n in prop_oneof![1u32..=6, Just(300u32), Just(MAX_LEVELS)],
        numel in prop_oneof![0u64..=3, 0u64..300],
        layers in 0usize..=5,
        codes in prop::collection::vec((any::<u8>(), 0u64..40), 5),
        rem_k in prop_oneof![0u32..4, any::<u8>().prop_map(u32::from)],
        data in prop::collection::vec(any::<u8>(), 0..80),
    ) {
        let mut plan = Plan { layers: layers.min(MAX_RUN_LAYERS), rem_k, ..Plan::default() };
        for (l, &(code, events)) in plan.layer.iter_mut().zip(&codes) {
            *l = Layer { k: u32::from(code >> 1), zeros: code & 1 == 1, events };
        }
        let b = runs_message_raw(numel, n, layers as u8, &plan, &data);
        match decode(&b) {
            Ok(d) => {
                prop_assert!(peek(&b).is_ok());
                for c in CODINGS {
                    prop_assert_eq!(decode(&encode(&d, c).unwrap()), Ok(d.clone()));
                }
            }
            Err(_) => prop_assert!(decode(&b).is_err()),
        }
    }
}

/// The frame a receiver decodes equals [`frame_from_quantized`] of the
/// sent message (the consensus uses the latter on a perfect channel), for
/// every coding, level count and sparsity, a frame reused across
/// messages of other sizes included; a full-precision tensor is refused.
#[test]
fn frame_from_a_quantized_message_equals_the_decoded_frame() {
    let mut made = Frame::default();
    let mut decoded = Frame::default();
    for (k, n) in [1u32, 2, 4, 7, 255].into_iter().enumerate() {
        for zero in [0.0, 0.5, 0.97, 1.0] {
            for len in [1usize, 37, 4096] {
                let seed = 1000 * k as u64 + len as u64 + (zero * 100.0) as u64;
                let tensors = vec![
                    TensorMsg::quantized(
                        vec![len as u32],
                        QuantizedTensor {
                            n,
                            r: 0.25,
                            levels: shaped_levels(seed, len, n, zero, Mags::Geometric(0.5)),
                        },
                    ),
                    TensorMsg::quantized(
                        vec![3, 2],
                        QuantizedTensor {
                            n,
                            r: 1.5,
                            levels: random_levels(seed + 1, 6, n, zero),
                        },
                    ),
                ];
                let m = Message {
                    sender: 3,
                    round: seed,
                    tensors,
                };
                for c in CODINGS {
                    let bytes = encode(&m, c).unwrap();
                    decode_frame_into(&bytes, &mut decoded).unwrap();
                    assert!(frame_from_quantized(&m, &mut made));
                    assert_eq!((made.sender, made.round), (decoded.sender, decoded.round));
                    assert_eq!(made.tensors().len(), decoded.tensors().len());
                    for (a, b) in made.tensors().iter().zip(decoded.tensors()) {
                        assert_eq!(a.shape, b.shape);
                        match (&a.payload, &b.payload) {
                            (FramePayload::Quantized(x), FramePayload::Quantized(y)) => {
                                assert_eq!(x, y, "n {n}, zero {zero}, len {len}, {c:?}")
                            }
                            _ => panic!("both frames hold quantized tensors"),
                        }
                    }
                }
            }
        }
    }
    let mixed = Message {
        sender: 0,
        round: 0,
        tensors: vec![
            TensorMsg::quantized(
                vec![1],
                QuantizedTensor {
                    n: 1,
                    r: 1.0,
                    levels: vec![1],
                },
            ),
            TensorMsg::full(vec![1], vec![0.5]),
        ],
    };
    assert!(!frame_from_quantized(&mixed, &mut made));
    assert!(made.tensors().is_empty());
}
