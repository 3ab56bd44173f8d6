//! Numbers as a person reads them: summaries with significant digits and axis ticks with
//! as many decimals as their spacing needs, whatever the plant's scale (radians, m³/s).
//!
//! Invariant: a nonzero finite value never prints as zero, and ticks a step apart never
//! print alike.

/// `v` to `digits` significant digits: a plain decimal from 0.0001 to a million, a
/// mantissa and exponent outside (`1.234e-5`); `0` for zero.
pub fn sig(v: f64, digits: usize) -> String {
    let digits = digits.max(1);
    if !v.is_finite() {
        return format!("{v}");
    }
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    let magnitude = a.log10().floor() as i64;
    if (-4..6).contains(&magnitude) {
        let decimals = (digits as i64 - 1 - magnitude).max(0) as usize;
        let s = format!("{v:.decimals$}");
        // Rounding up can carry into a new digit (9.9996 → 10.000): one decimal fewer.
        let rounded: f64 = s.parse().unwrap_or(v);
        if decimals > 0 && rounded.abs().log10().floor() as i64 > magnitude {
            return format!("{v:.prec$}", prec = decimals - 1);
        }
        s
    } else {
        format!("{v:.prec$e}", prec = digits - 1)
    }
}

/// `v` exactly (the shortest text that reads back as `v`), as a plain decimal from
/// 0.0001 to a million and with an exponent outside: `1e-8`, not `0.00000001`.
pub fn exact(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 || !v.is_finite() || (1e-4..1e6).contains(&a) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// A tick formatter for an axis from `lo` to `hi` with about `ticks` labels: every label
/// with the decimals the tick spacing needs (0.0001 apart: four), in scientific notation
/// where the values are tiny or huge; never `-0`; signs as the minus sign U+2212 (the
/// figures' font draws a hyphen as a dot at small sizes).
pub fn tick_formatter(lo: f64, hi: f64, ticks: usize) -> impl Fn(&f64) -> String {
    let plain = plain_tick_formatter(lo, hi, ticks);
    move |v: &f64| plain(v).replace('-', "\u{2212}")
}

fn plain_tick_formatter(lo: f64, hi: f64, ticks: usize) -> impl Fn(&f64) -> String {
    let span = (hi - lo).abs();
    let step = if span > 0.0 && span.is_finite() {
        span / ticks.max(1) as f64
    } else {
        lo.abs().max(1.0)
    };
    let largest = lo.abs().max(hi.abs());
    let scientific = largest > 0.0 && !(1e-3..1e6).contains(&largest);
    // Decimals that keep two ticks apart: one digit below the spacing's first.
    let step_digit = step.log10().floor() as i32;
    move |v: &f64| {
        let v = if v.abs() < step * 1e-9 { 0.0 } else { *v };
        if v == 0.0 {
            return "0".into();
        }
        // The fewest decimals that show this tick exactly (to a millionth of the
        // spacing), at most one digit below the spacing's first: 1, 1.5, 2 — not 1.0.
        let exact = |d: i32, x: f64| {
            let scale = 10f64.powi(d);
            ((x * scale).round() / scale - x).abs() <= step * 1e-6
        };
        if scientific {
            let exponent = v.abs().log10().floor() as i32;
            let m = v / 10f64.powi(exponent);
            let most = (exponent - step_digit + 1).clamp(0, 12);
            let d = (0..most).find(|&d| exact(d, m)).unwrap_or(most) as usize;
            format!("{m:.d$}e{exponent}")
        } else {
            let most = (1 - step_digit).clamp(0, 12);
            let d = (0..most).find(|&d| exact(d, v)).unwrap_or(most) as usize;
            format!("{v:.d$}")
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn significant_digits_keep_small_values_and_never_print_zero_for_nonzero() {
        assert_eq!(sig(0.000_104_2, 3), "0.000104");
        assert_eq!(sig(0.000_010_42, 3), "1.04e-5");
        assert_eq!(sig(0.012_345, 4), "0.01235");
        assert_eq!(sig(25.486, 5), "25.486");
        assert_eq!(sig(-3.882, 4), "-3.882");
        assert_eq!(sig(0.0, 4), "0");
        assert_eq!(sig(9.99996, 4), "10.00");
        assert_eq!(sig(2.5e7, 3), "2.50e7");
        assert_eq!(exact(1e-8), "1e-8");
        assert_eq!(exact(0.05), "0.05");
        assert_eq!(exact(-2.5e-6), "-2.5e-6");
        for v in [1e-12, 3e-7, 1e-4, 0.5, 7.0, 1e9] {
            let s = sig(v, 3);
            assert!(s.parse::<f64>().unwrap() > 0.0, "{v}: {s}");
        }
    }

    #[test]
    fn ticks_a_step_apart_differ_and_zero_has_no_sign() {
        let f = plain_tick_formatter(0.0, 1e-4, 5);
        let labels: Vec<String> = (0..=5).map(|i| f(&(i as f64 * 2e-5))).collect();
        assert_eq!(labels[1], "2e-5");
        assert_eq!(f(&1.2e-4), "1.2e-4");
        let mut unique = labels.clone();
        unique.dedup();
        assert_eq!(unique.len(), 6, "{labels:?}");
        assert_eq!(tick_formatter(-1.0, 1.0, 5)(&-0.5), "\u{2212}0.5");
        let f = plain_tick_formatter(-1.0, 1.0, 5);
        assert_eq!(f(&-1e-17), "0");
        assert_eq!(f(&0.4), "0.4");
        assert_eq!(f(&1.0), "1");
        let f = plain_tick_formatter(0.0, 20.0, 5);
        assert_eq!(f(&20.0), "20");
        assert_eq!(f(&2.5), "2.5");
        let f = plain_tick_formatter(0.1995, 0.2005, 5);
        assert_ne!(f(&0.1998), f(&0.2000));
    }
}
