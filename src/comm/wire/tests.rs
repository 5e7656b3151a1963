use super::*;
use crate::comm::quant::Quantizer;
use crate::comm::testutil::{LSTM_PARAMS, lstm_message, lstm_tensors, rng};
use proptest::prelude::*;
use rand::Rng;

const CODINGS: [Coding; 2] = [Coding::Entropy, Coding::FixedWidth];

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
fn entropy_never_larger_than_fixed() {
    for n in [1u32, 2, 3, 8, 300] {
        for zero in [0.0, 0.5, 0.95] {
            for len in [0usize, 1, 3, 17, 1000] {
                let m = levels_msg(n, 1.0, random_levels(9, len, n, zero));
                let e = encode(&m, Coding::Entropy).unwrap().len();
                let f = encode(&m, Coding::FixedWidth).unwrap().len();
                assert!(e <= f, "n={n} zero={zero} len={len}: {e} > {f}");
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
    let m = lstm_message(&t, 1, 3);
    let bytes = encode(&m, Coding::Entropy).unwrap();
    for cut in 0..bytes.len() {
        assert!(peek(&bytes[..cut]).is_err());
        if cut % 97 == 0 || cut + 8 > bytes.len() {
            assert!(decode(&bytes[..cut]).is_err());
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
    for n in [1u32, 0, 4, 1, 0] {
        let src = lstm_message(&t, n, u64::from(n));
        let bytes = encode(&src, Coding::Entropy).unwrap();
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
                0.0f64..=1.0,
                Just(seed),
            )
        })
        .prop_map(|(shape, full, values, n, r, zero, seed)| {
            let payload = if full {
                Payload::Full(values)
            } else {
                Payload::Quantized(QuantizedTensor {
                    n,
                    r,
                    levels: random_levels(seed, values.len(), n, zero),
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
        let mut bytes = encode(&m, Coding::Entropy).unwrap();
        if !bytes.is_empty() {
            for (i, v) in edits {
                let k = i.index(bytes.len());
                bytes[k] = v;
            }
        }
        if let Ok(d) = decode(&bytes) {
            prop_assert_eq!(decode(&encode(&d, Coding::Entropy).unwrap()), Ok(d));
        }
        let _ = peek(&bytes);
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
        "{:>6} {:>3} {:>9} {:>9} {:>9} {:>8}",
        "values", "n", "entropy", "fixed", "log2(2n+1)", "H(lvl)"
    );
    for ortho in [false, true] {
        for n in [1u32, 2, 4, 8] {
            let (mut e, mut f, mut h) = (0.0, 0.0, 0.0);
            for seed in 0..5 {
                let t = lstm_tensors(100 + seed, ortho);
                e += bits_per_param(&t, n, Coding::Entropy, seed) / 5.0;
                f += bits_per_param(&t, n, Coding::FixedWidth, seed) / 5.0;
                h += level_entropy(&lstm_message(&t, n, seed)) / 5.0;
            }
            let name = if ortho { "ortho" } else { "gauss" };
            println!(
                "{name:>6} {n:>3} {e:>9.4} {f:>9.4} {:>9.4} {h:>8.4}",
                f64::from(2 * n + 1).log2()
            );
        }
    }
    let t = lstm_tensors(7, false);
    let raw_mb = (LSTM_PARAMS * 4) as f64 / 1e6;
    println!("\nthroughput, MB/s of f32 parameter data (median of 15 runs x 20 reps)");
    println!(
        "{:>3} {:>8} {:>10} {:>10} {:>10}",
        "n", "coding", "quantize", "encode", "decode"
    );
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
        raw_mb / v[7]
    };
    for n in [0u32, 1, 2, 4, 8] {
        for c in CODINGS {
            if n == 0 && c == Coding::FixedWidth {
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
                time(&mut || {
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
            println!(
                "{n:>3} {:>8} {quant:>10.1} {enc:>10.1} {dec:>10.1}",
                format!("{c:?}")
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
