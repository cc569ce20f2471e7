//! Numbers for `trajectory.csv`, written byte for byte as Rust's `Display` writes them
//! (shortest round-trip digits, never an exponent), at a fraction of `core::fmt`'s cost.
//!
//! Written by hand over Żmij (the `zmij` crate, a Schubfach formatter that took 45 % of Ryū's
//! instructions on a flight's numbers) because no crate prints Display's form: Żmij (and every
//! fast formatter) switches to an exponent for small and large magnitudes (`1e-7`), Display
//! never does (`0.0000001`). The digits are Żmij's, the same shortest, closest digits Display's
//! Grisu/Dragon4 finds, except where two shortest candidates are equally close (the value is
//! exactly halfway, as 785 462 089 410 522.25 between `…522.2` and `…522.3`): the two break that
//! tie differently, so a value that can be such a tie is written by `core::fmt` itself. A
//! property test over every bit pattern holds the two equal.

/// Appends `v` as `format!("{v}")` would.
pub fn push_f64(out: &mut Vec<u8>, v: f64) {
    if !v.is_finite() {
        out.extend_from_slice(if v.is_nan() {
            b"NaN"
        } else if v > 0.0 {
            b"inf"
        } else {
            b"-inf"
        });
        return;
    }
    if may_be_a_tie(v) {
        use std::io::Write as _;
        let _ = write!(out, "{v}");
        return;
    }
    let mut buf = zmij::Buffer::new();
    let s = buf.format_finite(v).as_bytes();
    // Żmij writes an exponent only where its shortest digits put the point: below 1e-5, or
    // from 1e16 on. A number well inside that range is not searched for the `e` (the search
    // was 15 % of the formatting's instructions).
    let a = v.abs();
    if (2e-5..1e15).contains(&a) || a == 0.0 || !s.contains(&b'e') {
        // Żmij's form without an exponent is Display's but for a whole number's `.0`: most of a
        // flight's numbers take this path, past the digits' reshuffling below
        out.extend_from_slice(s.strip_suffix(b".0").unwrap_or(s));
        return;
    }
    let (negative, s) = match s.split_first() {
        Some((b'-', rest)) => (true, rest),
        _ => (false, s),
    };
    // Żmij writes `d.ddd`, `ddd.d`, `0.000ddd` or `d.ddde±x`: gather the digits and the
    // decimal point's position among them.
    let (mantissa, exponent) = match s.iter().position(|&c| c == b'e') {
        Some(i) => (&s[..i], parse_exponent(&s[i + 1..])),
        None => (s, 0),
    };
    let mut digits = [0u8; 40];
    let (mut n, mut point) = (0usize, None);
    for &c in mantissa {
        if c == b'.' {
            point = Some(n);
        } else if n < digits.len() {
            digits[n] = c;
            n += 1;
        }
    }
    let mut point = point.unwrap_or(n) as i32 + exponent;
    // leading zeros ("0.001" → "1", point moves left), trailing zeros of the fraction
    let mut first = 0;
    while first < n && digits[first] == b'0' {
        first += 1;
        point -= 1;
    }
    while n > first && digits[n - 1] == b'0' {
        n -= 1;
    }
    if negative {
        out.push(b'-');
    }
    let digits = &digits[first..n];
    if digits.is_empty() {
        out.push(b'0');
        return;
    }
    let len = digits.len() as i32;
    if point <= 0 {
        out.extend_from_slice(b"0.");
        out.extend(std::iter::repeat_n(b'0', (-point) as usize));
        out.extend_from_slice(digits);
    } else if point >= len {
        out.extend_from_slice(digits);
        out.extend(std::iter::repeat_n(b'0', (point - len) as usize));
    } else {
        out.extend_from_slice(&digits[..point as usize]);
        out.push(b'.');
        out.extend_from_slice(&digits[point as usize..]);
    }
}

/// Whether `v` (finite) may lie exactly halfway between two shortest decimal candidates: its
/// exact decimal expansion is then at most 18 significant digits long (the shortest form has
/// at most 17). With `v = m 2^e`, `m` odd: for `e < 0` the expansion is `m 5^-e` scaled, for
/// `e ≥ 0` an integer, exact below 2^53 (every integer there is a double, so the shortest form
/// is the integer itself).
fn may_be_a_tie(v: f64) -> bool {
    let bits = v.to_bits();
    let exp_bits = ((bits >> 52) & 0x7ff) as i32;
    let frac = bits & ((1 << 52) - 1);
    let (mut m, mut e) = match exp_bits {
        0 => (frac, -1074),
        _ => (frac | (1 << 52), exp_bits - 1075),
    };
    if m == 0 {
        return false;
    }
    let zeros = m.trailing_zeros();
    m >>= zeros;
    e += zeros as i32;
    if e >= 0 {
        return v.abs() >= 9_007_199_254_740_992.0; // 2^53
    }
    if -e > 26 {
        return false; // 5^27 > 10^18: the expansion is longer than any tie's
    }
    // A tie lies halfway between two neighbours with one decimal fewer than its `-e`, so
    // 10^(e+1) apart, both within the half ulp around it: the ulp, 2^(E−52) for a normal `v` of
    // binary exponent E, is at least 10^(e+1). Where it is not (0.5, 0.25, a flight's
    // few-bit numbers), no tie: `10 (E − 52) ≥ 34 (e + 1)` is that bound with log2 10 < 3.4.
    let ulp_exp = exp_bits.max(1) - 1075;
    if 10 * ulp_exp < 34 * (e + 1) {
        return false;
    }
    u128::from(m) * 5u128.pow((-e) as u32) < 1_000_000_000_000_000_000
}

fn parse_exponent(s: &[u8]) -> i32 {
    let (sign, s) = match s.split_first() {
        Some((b'-', rest)) => (-1, rest),
        Some((b'+', rest)) => (1, rest),
        _ => (1, s),
    };
    sign * s
        .iter()
        .fold(0i32, |acc, &c| acc * 10 + i32::from(c.wrapping_sub(b'0')))
}

/// Appends an integer as `Display` writes it.
pub fn push_int(out: &mut Vec<u8>, v: impl itoa::Integer) {
    let mut buf = itoa::Buffer::new();
    out.extend_from_slice(buf.format(v).as_bytes());
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn show(v: f64) -> String {
        let mut out = Vec::new();
        push_f64(&mut out, v);
        String::from_utf8(out).unwrap_or_default()
    }

    #[test]
    fn the_corners_read_as_display_writes_them() {
        for v in [
            0.0,
            -0.0,
            1.0,
            -1.0,
            0.1,
            1e-7,
            1.5e-7,
            1e20,
            1.2345e16,
            123.456,
            5e-324,
            f64::MAX,
            f64::MIN_POSITIVE,
            f64::EPSILON,
            1e15,
            1e16,
            1e17,
            0.3,
            2.0 / 3.0,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            9.8,
            1232.3639823708486,
            785_462_089_410_522.0 + 0.25, // a tie: halfway between …522.2 and …522.3
            0.125,
            1e23,
            2f64.powi(60),
            0.1 + 0.2,
        ] {
            assert_eq!(show(v), format!("{v}"), "{v:e}");
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(100_000))]
        #[test]
        fn any_bits_read_as_display_writes_them(bits in any::<u64>()) {
            let v = f64::from_bits(bits);
            prop_assert_eq!(show(v), format!("{v}"));
        }

        #[test]
        fn flight_magnitudes_read_as_display_writes_them(v in -1e4f64..1e4) {
            prop_assert_eq!(show(v), format!("{v}"));
        }

        /// Numbers of few bits, `m 2^-k`: the ones whose exact expansion is short, among them
        /// every tie (Display and the fast formatter round a tie apart).
        #[test]
        fn few_bit_numbers_and_ties_read_as_display_writes_them(
            k in 1i32..=26,
            m in 1u64..(1 << 53),
            negative in any::<bool>(),
        ) {
            let m = (m >> (k as u32 * 53 / 27).min(52)) | 1;
            let v = m as f64 * 2f64.powi(-k);
            let v = if negative { -v } else { v };
            prop_assert_eq!(show(v), format!("{v}"));
        }

        /// Around the magnitudes where Żmij turns to an exponent (1e-5, 1e16) and where
        /// `push_f64` stops looking for one (2e-5..1e15), log-uniform.
        #[test]
        fn magnitudes_at_the_exponent_bounds_read_as_display_writes_them(
            decade in prop::sample::select(vec![-6.0, -5.0, -4.7, 14.0, 15.0, 16.0]),
            within in 0.0f64..1.0,
            negative in any::<bool>(),
        ) {
            let v = 10f64.powf(decade + within);
            let v = if negative { -v } else { v };
            prop_assert_eq!(show(v), format!("{v}"));
        }
    }
}
