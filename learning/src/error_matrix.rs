//! The continual-learning figures of an error matrix (docs/STUDY.md, "Protocol and figures"): `e[i][j]` is the
//! error on task `j`'s test set after learning task `i`, rows in learning order.
//!
//! - learning error `LE = mean_i e[i][i]`;
//! - average error `AE_i = mean_{j <= i} e[i][j]`;
//! - forgetting `FM = mean_{j < T} (e[T][j] - min_{j <= k < T} e[k][j])` (the minimum
//!   over the rows in which task `j` had been learned, before the last).
//!
//! Entries above the diagonal (tasks not learned yet) are never read. For a figure where
//! higher is better (AP) the same definitions hold with the minimum replaced by the
//! maximum and the forgetting's difference reversed, so that forgetting stays positive.

/// Whether lower or higher values of a figure are better.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Better {
    Lower,
    Higher,
}

/// `LE`; `None` for an empty matrix.
pub fn learning_error(e: &[Vec<f64>]) -> Option<f64> {
    mean((0..e.len()).map(|i| e[i][i]))
}

/// `AE_i` for every row.
pub fn average_errors(e: &[Vec<f64>]) -> Vec<f64> {
    e.iter()
        .enumerate()
        .filter_map(|(i, row)| mean(row[..=i].iter().copied()))
        .collect()
}

/// `FM`; `None` with fewer than two tasks.
pub fn forgetting(e: &[Vec<f64>], better: Better) -> Option<f64> {
    let t = e.len().checked_sub(1)?;
    mean((0..t).map(|j| {
        let past = (j..t).map(|k| e[k][j]);
        match better {
            Better::Lower => e[t][j] - past.fold(f64::INFINITY, f64::min),
            Better::Higher => past.fold(f64::NEG_INFINITY, f64::max) - e[t][j],
        }
    }))
}

fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (mut sum, mut n) = (0.0, 0usize);
    for v in values {
        sum += v;
        n += 1;
    }
    (n > 0).then(|| sum / n as f64)
}

/// Mean and sample standard deviation (0 for one value); `None` for none.
pub fn mean_std(values: &[f64]) -> Option<(f64, f64)> {
    let m = mean(values.iter().copied())?;
    let n = values.len();
    let var = if n > 1 {
        values.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1) as f64
    } else {
        0.0
    };
    Some((m, var.sqrt()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-12, "{a} != {b}");
    }

    /// Unlearned entries hold NaN: a definition that read them would return NaN.
    const X: f64 = f64::NAN;

    #[test]
    fn two_by_two_by_hand() {
        let e = vec![vec![0.2, X], vec![0.5, 0.1]];
        close(learning_error(&e).unwrap(), (0.2 + 0.1) / 2.0);
        let ae = average_errors(&e);
        close(ae[0], 0.2);
        close(ae[1], (0.5 + 0.1) / 2.0);
        // Task 1's error rose from 0.2 to 0.5.
        close(forgetting(&e, Better::Lower).unwrap(), 0.3);
    }

    #[test]
    fn three_by_three_by_hand() {
        let e = vec![
            vec![0.30, X, X],
            vec![0.20, 0.40, X],
            vec![0.35, 0.60, 0.10],
        ];
        close(learning_error(&e).unwrap(), (0.30 + 0.40 + 0.10) / 3.0);
        let ae = average_errors(&e);
        close(ae[0], 0.30);
        close(ae[1], 0.30);
        close(ae[2], (0.35 + 0.60 + 0.10) / 3.0);
        // Task 1: best before the last row 0.20 (row 2), now 0.35 -> 0.15.
        // Task 2: best 0.40, now 0.60 -> 0.20. FM = 0.175.
        close(forgetting(&e, Better::Lower).unwrap(), 0.175);
    }

    #[test]
    fn higher_is_better_forgetting_stays_positive() {
        let e = vec![
            vec![0.60, X, X],
            vec![0.70, 0.50, X],
            vec![0.40, 0.45, 0.80],
        ];
        // Task 1: best 0.70, now 0.40 -> 0.30; task 2: best 0.50, now 0.45 -> 0.05.
        close(forgetting(&e, Better::Higher).unwrap(), 0.175);
        close(learning_error(&e).unwrap(), (0.60 + 0.50 + 0.80) / 3.0);
    }

    #[test]
    fn one_task_has_no_forgetting_and_no_matrix_no_figures() {
        assert_eq!(forgetting(&[vec![0.1]], Better::Lower), None);
        assert_eq!(learning_error(&[]), None);
        assert!(average_errors(&[]).is_empty());
    }

    #[test]
    fn mean_and_sample_std() {
        let (m, s) = mean_std(&[1.0, 2.0, 3.0, 4.0]).unwrap();
        close(m, 2.5);
        close(s, (5.0f64 / 3.0).sqrt());
        assert_eq!(mean_std(&[2.0]), Some((2.0, 0.0)));
        assert_eq!(mean_std(&[]), None);
    }
}
