//! Minimum-cost assignment on a rectangular cost matrix (Hungarian / Kuhn-Munkres), O(n² m).
//!
//! The shortest-augmenting-path form with row and column potentials (Jonker-Volgenant style, as
//! in the classic e-maxx formulation): rows are added one at a time, each by a Dijkstra-like
//! search over reduced costs, so the whole solve is `O(n² m)` for `n <= m` (the matrix is
//! transposed when it has more rows than columns). Every row is assigned when `rows <= cols`,
//! every column otherwise: a *complete* assignment of the smaller side, the same optimum that
//! `scipy.optimize.linear_sum_assignment` (which SORT uses) returns.
//!
//! Why our own: the problem is small (tens of boxes), the code is short, and it is tested against
//! a brute-force solver on random matrices below.

/// Why a matrix cannot be assigned.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum AssignmentError {
    #[error("cost matrix has {found} entries, {rows}x{cols} needs {expected}")]
    WrongSize {
        rows: usize,
        cols: usize,
        found: usize,
        expected: usize,
    },
    #[error("cost at row {row}, column {col} is {cost}, not finite")]
    NonFiniteCost { row: usize, col: usize, cost: f64 },
}

/// An optimal assignment: `row_to_col[r]` is the column of row `r` (`None` when unassigned).
#[derive(Clone, Debug, PartialEq)]
pub struct Assignment {
    pub row_to_col: Vec<Option<usize>>,
    /// Sum of the assigned costs.
    pub total_cost: f64,
}

impl Assignment {
    /// The `(row, col)` pairs, sorted by row.
    pub fn pairs(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        self.row_to_col
            .iter()
            .enumerate()
            .filter_map(|(row, col)| col.map(|col| (row, col)))
    }
}

/// Minimises the total cost of assigning rows to columns of the row-major `rows x cols` matrix
/// `cost`, with `min(rows, cols)` pairs.
pub fn solve(cost: &[f64], rows: usize, cols: usize) -> Result<Assignment, AssignmentError> {
    let expected = rows * cols;
    if cost.len() != expected {
        return Err(AssignmentError::WrongSize {
            rows,
            cols,
            found: cost.len(),
            expected,
        });
    }
    if let Some(index) = cost.iter().position(|c| !c.is_finite()) {
        return Err(AssignmentError::NonFiniteCost {
            row: index / cols,
            col: index % cols,
            cost: cost[index],
        });
    }
    let mut row_to_col = vec![None; rows];
    if rows == 0 || cols == 0 {
        return Ok(Assignment {
            row_to_col,
            total_cost: 0.0,
        });
    }
    if rows <= cols {
        for (row, col) in solve_wide(rows, cols, |r, c| cost[r * cols + c])
            .into_iter()
            .enumerate()
        {
            row_to_col[row] = Some(col);
        }
    } else {
        // Transpose: columns become the rows to assign.
        for (col, row) in solve_wide(cols, rows, |c, r| cost[r * cols + c])
            .into_iter()
            .enumerate()
        {
            row_to_col[row] = Some(col);
        }
    }
    let total_cost = row_to_col
        .iter()
        .enumerate()
        .filter_map(|(r, c)| c.map(|c| cost[r * cols + c]))
        .sum();
    Ok(Assignment {
        row_to_col,
        total_cost,
    })
}

/// The core for `n <= m`: returns the column of each of the `n` rows.
fn solve_wide(n: usize, m: usize, cost: impl Fn(usize, usize) -> f64) -> Vec<usize> {
    // 1-based arrays with a virtual column 0, as in the textbook formulation.
    let mut u = vec![0.0_f64; n + 1]; // row potentials
    let mut v = vec![0.0_f64; m + 1]; // column potentials
    let mut col_owner = vec![0_usize; m + 1]; // row (1-based) matched to each column, 0 = free
    let mut way = vec![0_usize; m + 1]; // previous column on the augmenting path
    let mut min_to = vec![f64::INFINITY; m + 1];
    let mut used = vec![false; m + 1];
    for row in 1..=n {
        col_owner[0] = row;
        let mut col0 = 0;
        min_to.fill(f64::INFINITY);
        used.fill(false);
        loop {
            used[col0] = true;
            let row0 = col_owner[col0];
            let mut delta = f64::INFINITY;
            let mut col1 = 0;
            for col in 1..=m {
                if used[col] {
                    continue;
                }
                let reduced = cost(row0 - 1, col - 1) - u[row0] - v[col];
                if reduced < min_to[col] {
                    min_to[col] = reduced;
                    way[col] = col0;
                }
                if min_to[col] < delta {
                    delta = min_to[col];
                    col1 = col;
                }
            }
            // With finite costs and n <= m there is always a free column to reach.
            for col in 0..=m {
                if used[col] {
                    u[col_owner[col]] += delta;
                    v[col] -= delta;
                } else {
                    min_to[col] -= delta;
                }
            }
            col0 = col1;
            if col_owner[col0] == 0 {
                break;
            }
        }
        // Augment along the path back to the virtual column.
        loop {
            let prev = way[col0];
            col_owner[col0] = col_owner[prev];
            col0 = prev;
            if col0 == 0 {
                break;
            }
        }
    }
    let mut row_to_col = vec![0; n];
    for col in 1..=m {
        if col_owner[col] != 0 {
            row_to_col[col_owner[col] - 1] = col - 1;
        }
    }
    row_to_col
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt as _, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Brute force: every injection of the smaller side into the larger one.
    fn brute_force(cost: &[f64], rows: usize, cols: usize) -> f64 {
        fn go(
            cost: &[f64],
            rows: usize,
            cols: usize,
            row: usize,
            used: &mut Vec<bool>,
            acc: f64,
            best: &mut f64,
        ) {
            if row == rows {
                *best = best.min(acc);
                return;
            }
            for col in 0..cols {
                if !used[col] {
                    used[col] = true;
                    go(
                        cost,
                        rows,
                        cols,
                        row + 1,
                        used,
                        acc + cost[row * cols + col],
                        best,
                    );
                    used[col] = false;
                }
            }
        }
        if rows > cols {
            let transposed: Vec<f64> = (0..cols)
                .flat_map(|c| (0..rows).map(move |r| cost[r * cols + c]))
                .collect();
            return brute_force(&transposed, cols, rows);
        }
        let mut best = f64::INFINITY;
        go(cost, rows, cols, 0, &mut vec![false; cols], 0.0, &mut best);
        best
    }

    #[test]
    fn matches_brute_force_on_random_matrices() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for trial in 0..600 {
            let rows = rng.random_range(1..=6_usize);
            let cols = rng.random_range(1..=6_usize);
            // Mix of continuous costs, integer costs (many ties) and negative costs (-IoU).
            let cost: Vec<f64> = (0..rows * cols)
                .map(|_| match trial % 3 {
                    0 => rng.random_range(0.0..10.0),
                    1 => f64::from(rng.random_range(0..4_u8)),
                    _ => -rng.random_range(0.0..1.0),
                })
                .collect();
            let got = solve(&cost, rows, cols).expect("finite");
            let want = brute_force(&cost, rows, cols);
            assert!(
                (got.total_cost - want).abs() < 1e-9,
                "trial {trial}: {rows}x{cols} got {} want {want}",
                got.total_cost
            );
            // A complete assignment of the smaller side, each column at most once.
            assert_eq!(got.pairs().count(), rows.min(cols));
            let mut seen = vec![false; cols];
            for (_, c) in got.pairs() {
                assert!(!seen[c]);
                seen[c] = true;
            }
        }
    }

    #[test]
    fn small_known_case() {
        // The optimum is the anti-diagonal-ish 1 + 2 + 3... hand-checked: rows -> cols (1, 0, 2).
        let cost = [4.0, 1.0, 3.0, 2.0, 0.0, 5.0, 3.0, 2.0, 2.0];
        let a = solve(&cost, 3, 3).expect("solve");
        assert_eq!(a.row_to_col, vec![Some(1), Some(0), Some(2)]);
        assert!((a.total_cost - 5.0).abs() < 1e-12);
    }

    #[test]
    fn empty_and_bad_matrices() {
        let a = solve(&[], 0, 3).expect("empty");
        assert!(a.row_to_col.is_empty());
        let a = solve(&[], 2, 0).expect("empty");
        assert_eq!(a.row_to_col, vec![None, None]);
        assert!(matches!(
            solve(&[1.0, 2.0], 2, 2),
            Err(AssignmentError::WrongSize { .. })
        ));
        assert!(matches!(
            solve(&[1.0, f64::NAN], 1, 2),
            Err(AssignmentError::NonFiniteCost { row: 0, col: 1, .. })
        ));
    }
}
