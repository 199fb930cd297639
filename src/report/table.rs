//! Markdown tables.

/// Renders a markdown table; every row must have `header.len()` cells.
pub fn markdown(header: &[&str], rows: &[Vec<String>]) -> String {
    let mut out = format!(
        "| {} |\n|{}|\n",
        header.join(" | "),
        header.iter().map(|_| "---").collect::<Vec<_>>().join("|")
    );
    for r in rows {
        out.push_str(&format!("| {} |\n", r.join(" | ")));
    }
    out
}

/// Sample mean, sample standard deviation (ddof = 1) and the COPO paper's "cost spread"
/// (2 × standard error = 2·std/√K).
pub fn mean_std_spread(v: &[f64]) -> (f64, f64, f64) {
    let k = v.len() as f64;
    if v.is_empty() {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    let m = v.iter().sum::<f64>() / k;
    if v.len() < 2 {
        return (m, 0.0, 0.0);
    }
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (k - 1.0);
    (m, var.sqrt(), 2.0 * var.sqrt() / k.sqrt())
}

/// The p-th percentile (nearest rank on the sorted values); NaN for an empty slice.
pub fn percentile(values: &[f64], p: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut s = values.to_vec();
    s.sort_by(f64::total_cmp);
    s[((p / 100.0) * (s.len() - 1) as f64).round() as usize]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn t18_cost_spread_is_twice_the_standard_error() {
        // [0.3, 0.4, 0.5]: mean 0.4, sample std 0.1, spread 2·0.1/√3.
        let (m, s, spread) = mean_std_spread(&[0.3, 0.4, 0.5]);
        assert!((m - 0.4).abs() < 1e-12 && (s - 0.1).abs() < 1e-12);
        assert!((spread - 0.2 / 3f64.sqrt()).abs() < 1e-12);
        assert_eq!(
            markdown(&["a", "b"], &[vec!["1".into(), "2".into()]]),
            "| a | b |\n|---|---|\n| 1 | 2 |\n"
        );
    }

    #[test]
    fn percentile_is_the_nearest_rank() {
        assert_eq!(percentile(&[5.0, 1.0, 3.0, 2.0, 4.0], 50.0), 3.0);
        assert_eq!(percentile(&[5.0, 1.0, 3.0, 2.0, 4.0], 99.0), 5.0);
        assert!(percentile(&[], 50.0).is_nan());
    }
}
