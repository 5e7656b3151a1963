use super::bits::*;
use super::decode::*;
use super::encode::*;
use super::plan::*;
use super::*;

#[test]
fn rice_parameter_matches_the_geometric_optimum() {
    // Known optima (Gallager & van Voorhis): k grows like log2 of the
    // mean once the source is skewed.
    assert_eq!(best_k(0.0).0, 0);
    assert_eq!(best_k(0.5).0, 0);
    assert_eq!(best_k(0.76).0, 1);
    assert_eq!(best_k(0.8).0, 2);
    assert_eq!(best_k(0.999).0, 9);
    assert!(best_k(1.0 - 1e-12).0 <= MAX_RICE_K);
    // Within 3% of the entropy per event for p = 0.2 (H(p)/p = 3.61).
    let (_, bits) = best_k(0.8);
    assert!(bits > 3.61 && bits < 3.72, "{bits}");
}

#[test]
fn select_finds_the_gth_set_bit() {
    let mut x = 0x9E37_79B9_7F4A_7C15u64;
    for i in 0..5000u32 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let w = match i % 4 {
            0 => x,
            1 => x & (x >> 3),
            2 => x | (x << 5),
            _ => 1u64.rotate_left(i),
        };
        let mut y = w;
        for g in 0..u64::from(w.count_ones()) {
            assert_eq!(select(w, g), y.trailing_zeros(), "{w:#x} {g}");
            y &= y - 1;
        }
    }
    assert_eq!(select(!0, 63), 63);
    assert_eq!(select(1 << 63, 0), 63);
}

/// The run-time dispatched path (AVX2/BMI2 build when the CPU has it)
/// and the portable build of the same code agree bit for bit.
#[test]
fn portable_and_dispatched_paths_agree() {
    let mut x = 0x853C_49E6_748F_EA9Bu64;
    let mut rnd = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    for case in 0..400u64 {
        let n = [1u32, 2, 3, 4, 8, 40, 65_536][(case % 7) as usize];
        let len = (rnd() % 3000) as usize;
        let zero = (case % 5) as f64 / 4.0;
        let levels: Vec<i32> = (0..len)
            .map(|_| {
                if (rnd() >> 11) as f64 / (1u64 << 53) as f64 <= zero {
                    return 0;
                }
                let mut m = 1;
                while m < n && rnd() % 3 != 0 {
                    m += 1;
                }
                if rnd() % 2 == 0 {
                    m as i32
                } else {
                    -(m as i32)
                }
            })
            .collect();
        let (mut a, mut b) = (RunEncoder::default(), RunEncoder::default());
        let plan = a.encode(&levels, n).unwrap();
        assert_eq!(b.encode_impl::<false>(&levels, n), Some(plan));
        let (mut da, mut db) = (Vec::new(), Vec::new());
        a.out.write_bytes(&mut da);
        b.out.write_bytes(&mut db);
        assert_eq!(da, db, "case {case}");
        let sizes = plan.sizes(len as u64).unwrap();
        let mut out = vec![0; len];
        RunDecoder::default()
            .decode_impl(&plan, &sizes, n, &da, &mut out)
            .unwrap();
        assert_eq!(out, levels);
        // Out-of-range levels are caught by both.
        let mut bad = levels.clone();
        bad.push(n as i32 + 1);
        assert_eq!(a.encode(&bad, n), None);
        assert_eq!(b.encode_impl::<false>(&bad, n), None);
    }
}

#[test]
fn software_pext_and_pdep_match_the_definition() {
    let mut x = 0x2545_F491_4F6C_DD1Du64;
    for i in 0..4000u32 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let v = x.rotate_left(i);
        let sel = match i % 4 {
            0 => x,
            1 => x & x.rotate_left(7),
            2 => !0,
            _ => 0,
        };
        let (mut want, mut k) = (0u64, 0);
        for b in 0..64 {
            if sel >> b & 1 == 1 {
                want |= (v >> b & 1) << k;
                k += 1;
            }
        }
        assert_eq!(compress(v, sel), (want, k));
        // pdep is the inverse on the selected bits.
        assert_eq!(deposit(want, sel), v & sel);
    }
}

#[test]
fn bit_writer_and_peek_agree() {
    let mut w = BitWriter::default();
    let mut expect = Vec::new();
    let mut x = 0x9E37_79B9_7F4A_7C15u64;
    for i in 0..2000u32 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let width = if i % 97 == 0 { 64 } else { (x % 58) as u32 };
        let v = x & low_mask(width as usize);
        if i % 5 == 0 {
            let q = x % 200;
            w.put_unary(q);
            expect.push((0, q + 1, true));
        } else {
            w.put(v, width);
            expect.push((v, u64::from(width), false));
        }
    }
    let mut bytes = Vec::new();
    w.write_bytes(&mut bytes);
    assert_eq!(bytes.len() as u64, w.bits().div_ceil(8));
    let mut pos = 0u64;
    for (v, width, unary) in expect {
        if unary {
            let mut u = Unary::new(&bytes, pos);
            assert_eq!(u.next(), Ok(width - 1));
            assert_eq!(u.prev, pos + width);
        } else if width <= 57 {
            assert_eq!(peek(&bytes, pos) & low_mask(width as usize), v);
        } else {
            let lo = peek(&bytes, pos) & low_mask(32);
            let hi = peek(&bytes, pos + 32) & low_mask(32);
            assert_eq!(lo | hi << 32, v);
        }
        pos += width;
    }
    assert_eq!(pos, w.bits());
    // Past the end: zeros, and the unary reader stops.
    assert_eq!(peek(&bytes, 8 * bytes.len() as u64 + 3), 0);
    assert_eq!(
        Unary::new(&bytes[..0], 0).next(),
        Err(usize::MAX),
        "empty unary section"
    );
}
