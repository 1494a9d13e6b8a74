//! A series reduced for plotting at any length: the lowest and the highest point in each of a
//! fixed number of equal slices of the time axis (a min/max envelope per pixel column). A line
//! drawn through them in time order has the full series' visible shape; a series with fewer
//! points than columns is kept whole.

/// A point (t, value).
pub type Point = (f64, f64);

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Envelope {
    t_end: f64,
    columns: usize,
    /// Per column: its lowest and its highest point (one point twice while it has one). Empty
    /// while the series is short: hundreds of envelopes of a short run cost no columns.
    cols: Vec<Option<(Point, Point)>>,
    /// Columns are whole samples while the series is short: every point, in order.
    exact: Vec<Point>,
    exact_full: bool,
}

impl Envelope {
    /// `columns` slices of [0, t_end]. A non-finite value is left out: no figure can place it.
    pub fn new(t_end: f64, columns: usize) -> Self {
        Self { t_end: t_end.max(f64::MIN_POSITIVE), columns: columns.max(1), cols: Vec::new(), exact: Vec::new(), exact_full: false }
    }

    pub fn push(&mut self, t: f64, v: f64) {
        if !v.is_finite() || !t.is_finite() {
            return;
        }
        if !self.exact_full {
            if self.exact.len() < 2 * self.columns {
                self.exact.push((t, v));
                return;
            }
            self.exact_full = true;
            self.cols = vec![None; self.columns];
            for (t, v) in std::mem::take(&mut self.exact) {
                self.column(t, v);
            }
        }
        self.column(t, v);
    }

    fn column(&mut self, t: f64, v: f64) {
        let n = self.cols.len();
        let c = ((t / self.t_end * n as f64).floor().max(0.0) as usize).min(n - 1);
        let slot = &mut self.cols[c];
        match slot {
            None => *slot = Some(((t, v), (t, v))),
            Some((lo, hi)) => {
                if v < lo.1 {
                    *lo = (t, v);
                }
                if v > hi.1 {
                    *hi = (t, v);
                }
            }
        }
    }

    /// The points to draw, in time order: at most two a column.
    pub fn points(&self) -> Vec<Point> {
        if !self.exact_full {
            return self.exact.clone();
        }
        let mut out = Vec::with_capacity(2 * self.cols.len());
        for (lo, hi) in self.cols.iter().flatten() {
            let (a, b) = if lo.0 <= hi.0 { (lo, hi) } else { (hi, lo) };
            out.push(*a);
            if b != a {
                out.push(*b);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn a_short_series_is_kept_whole() {
        let mut e = Envelope::new(10.0, 8);
        for k in 0..16 {
            e.push(k as f64 * 0.5, (k * k) as f64);
        }
        assert_eq!(e.points().len(), 16);
        assert_eq!(e.points()[15], (7.5, 225.0));
    }

    proptest! {
        /// Whatever the series: at most two points a column, in time order, each one of the
        /// series' own, and every column's extremes among them.
        #[test]
        fn the_envelope_keeps_each_columns_extremes(vals in proptest::collection::vec(-1e6f64..1e6, 0..3000), cols in 1usize..50) {
            let t_end = vals.len().max(1) as f64;
            let mut e = Envelope::new(t_end, cols);
            for (k, v) in vals.iter().enumerate() {
                e.push(k as f64, *v);
            }
            let pts = e.points();
            prop_assert!(pts.len() <= (2 * cols).max(vals.len().min(2 * cols)));
            prop_assert!(pts.windows(2).all(|w| w[0].0 <= w[1].0));
            for p in &pts {
                prop_assert_eq!(vals[p.0 as usize], p.1);
            }
            if vals.len() > 2 * cols {
                for c in 0..cols {
                    let in_col: Vec<f64> = vals.iter().enumerate().filter(|(k, _)| ((*k as f64 / t_end * cols as f64).floor() as usize).min(cols - 1) == c).map(|(_, v)| *v).collect();
                    if in_col.is_empty() { continue; }
                    let (lo, hi) = in_col.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(*v), b.max(*v)));
                    prop_assert!(pts.iter().any(|p| p.1 == lo) && pts.iter().any(|p| p.1 == hi));
                }
            }
        }
    }
}
