//! Communication graphs: undirected, connected, weighted, no self-loops. Player ids are 0-based
//! inside the library and 1-based wherever a person reads or writes them, as in the paper.

use nalgebra::DMatrix;
use thiserror::Error;

use super::rng::SplitMix64;

/// Why a graph is refused. Players are named by 1-based number, but for Disconnected's components
/// (0-based indices, printed 1-based).
#[derive(Debug, Error, Clone, PartialEq)]
pub enum GraphError {
    /// The graph is not connected; holds its components, each sorted.
    #[error("graph is disconnected; its components are {}", fmt_components(.0))]
    Disconnected(Vec<Vec<usize>>),
    /// An edge from this player to itself.
    #[error("self-loop on player {0}")]
    SelfLoop(usize),
    /// An edge (i, j) naming a player outside 1..=N; holds i, j and N.
    #[error("edge [{0}, {1}] names a player outside 1..={2}")]
    OutOfRange(usize, usize, usize),
    /// The edge (i, j) appears twice, in either orientation.
    #[error("edge [{0}, {1}] is listed twice")]
    Duplicate(usize, usize),
    /// A weight that is not finite and positive, with the edge it is on.
    #[error("edge weight {0} on [{1}, {2}] must be finite and > 0")]
    BadWeight(f64, usize, usize),
    /// Any other refusal of the graph's specification (kind, size, weights, p, rows), as a message.
    #[error("{0}")]
    Spec(String),
}

fn fmt_components(c: &[Vec<usize>]) -> String {
    c.iter()
        .map(|comp| format!("{{{}}}", comp.iter().map(|v| (v + 1).to_string()).collect::<Vec<_>>().join(", ")))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The most edges a graph has. Each player keeps a copy of every estimate its neighbours
/// send, 2 E n values in all; beyond a million edges (n >= N >= 1,415) that is more than the
/// 16 GiB the memory estimate allows, so the graph is refused before it is built.
pub const MAX_EDGES: usize = 1_000_000;

fn too_many_edges(count: u64) -> GraphError {
    GraphError::Spec(format!(
        "{count} edges is more than the limit of {MAX_EDGES}: every player keeps a copy of each neighbour's estimates, which a graph this dense would not fit in memory"
    ))
}

/// An undirected, connected, weighted graph on players 0..N without self-loops, checked when built.
#[derive(Debug, Clone)]
pub struct Graph {
    /// Sorted neighbour lists with weights; sorting fixes the order of every consensus sum.
    adj: Vec<Vec<(usize, f64)>>,
}

impl Graph {
    /// From 0-based edges and weights; checks range, loops, duplicates and connectivity.
    pub fn from_edges(players: usize, edges: &[(usize, usize)], weights: Option<&[f64]>) -> Result<Self, GraphError> {
        if let Some(w) = weights {
            if w.len() != edges.len() {
                return Err(GraphError::Spec(format!("graph.weights has {} values for {} edges", w.len(), edges.len())));
            }
        }
        if edges.len() > MAX_EDGES {
            return Err(too_many_edges(edges.len() as u64));
        }
        let mut adj = vec![Vec::new(); players];
        for (e, &(i, j)) in edges.iter().enumerate() {
            if i >= players || j >= players {
                return Err(GraphError::OutOfRange(i + 1, j + 1, players));
            }
            if i == j {
                return Err(GraphError::SelfLoop(i + 1));
            }
            let w = weights.map_or(1.0, |w| w[e]);
            if !(w.is_finite() && w > 0.0) {
                return Err(GraphError::BadWeight(w, i + 1, j + 1));
            }
            adj[i].push((j, w));
            adj[j].push((i, w));
        }
        // Duplicates found once the lists are sorted: a scan per edge cost a dense graph of
        // 10,000 players minutes. The first found has i < j, the other end's list holding it too.
        for (i, list) in adj.iter_mut().enumerate() {
            list.sort_by_key(|&(j, _)| j);
            if let Some(w) = list.windows(2).find(|w| w[0].0 == w[1].0) {
                return Err(GraphError::Duplicate(i + 1, w[0].0 + 1));
            }
        }
        let g = Self { adj };
        let comps = g.components();
        if comps.len() > 1 {
            return Err(GraphError::Disconnected(comps));
        }
        Ok(g)
    }

    /// The ring 0-1-..-(n-1)-0; for n = 1 no edge, for n = 2 the one edge.
    pub fn ring(n: usize) -> Result<Self, GraphError> {
        match n {
            0 => Err(GraphError::Spec("a graph needs at least one player".into())),
            1 => Self::from_edges(1, &[], None),
            2 => Self::from_edges(2, &[(0, 1)], None),
            _ => Self::from_edges(n, &(0..n).map(|i| (i, (i + 1) % n)).collect::<Vec<_>>(), None),
        }
    }

    /// The path 0-1-..-(n-1).
    pub fn path(n: usize) -> Result<Self, GraphError> {
        Self::from_edges(n, &(1..n).map(|i| (i - 1, i)).collect::<Vec<_>>(), None)
    }

    /// The star with player 0 at its centre.
    pub fn star(n: usize) -> Result<Self, GraphError> {
        Self::from_edges(n, &(1..n).map(|i| (0, i)).collect::<Vec<_>>(), None)
    }

    /// Every pair joined; refused beyond [`MAX_EDGES`] before the edges are listed.
    pub fn complete(n: usize) -> Result<Self, GraphError> {
        let count = (n as u64).saturating_mul(n.saturating_sub(1) as u64) / 2;
        if count > MAX_EDGES as u64 {
            return Err(too_many_edges(count));
        }
        let edges: Vec<_> = (0..n).flat_map(|i| (i + 1..n).map(move |j| (i, j))).collect();
        Self::from_edges(n, &edges, None)
    }

    /// rows x cols lattice; `rows` defaults to the largest divisor of n not above sqrt(n).
    pub fn grid(n: usize, rows: Option<usize>) -> Result<Self, GraphError> {
        let rows = rows.unwrap_or_else(|| (1..=n).filter(|r| n % r == 0 && r * r <= n).max().unwrap_or(1));
        if rows == 0 || n % rows != 0 {
            return Err(GraphError::Spec(format!("graph.rows = {rows} does not divide the {n} players")));
        }
        let cols = n / rows;
        let mut edges = Vec::new();
        for r in 0..rows {
            for c in 0..cols {
                let v = r * cols + c;
                if c + 1 < cols {
                    edges.push((v, v + 1));
                }
                if r + 1 < rows {
                    edges.push((v, v + cols));
                }
            }
        }
        Self::from_edges(n, &edges, None)
    }

    /// Erdos-Renyi G(n, p) from `seed`; refused (components named) if the draw is disconnected.
    pub fn random(n: usize, p: f64, seed: u64) -> Result<Self, GraphError> {
        if !(0.0..=1.0).contains(&p) {
            return Err(GraphError::Spec(format!("graph.p = {p} must be in [0, 1]")));
        }
        let mut rng = SplitMix64::new(seed);
        let mut edges = Vec::new();
        for i in 0..n {
            for j in i + 1..n {
                if rng.next_f64() < p {
                    edges.push((i, j));
                    if edges.len() > MAX_EDGES {
                        return Err(too_many_edges(edges.len() as u64));
                    }
                }
            }
        }
        Self::from_edges(n, &edges, None).map_err(|e| match e {
            GraphError::Disconnected(c) => GraphError::Spec(format!(
                "random graph (seed {seed}, p {p}) is disconnected; its components are {}; pick another seed or a larger p",
                fmt_components(&c)
            )),
            e => e,
        })
    }

    /// N, the number of players.
    pub fn players(&self) -> usize {
        self.adj.len()
    }

    /// Sorted (neighbour, weight) pairs of player i.
    pub fn neighbors(&self, i: usize) -> &[(usize, f64)] {
        &self.adj[i]
    }

    /// The number of neighbours of player i.
    pub fn degree(&self, i: usize) -> usize {
        self.adj[i].len()
    }

    /// Undirected edges (i < j) with weights, in lexicographic order.
    pub fn edges(&self) -> Vec<(usize, usize, f64)> {
        let mut out = Vec::new();
        for (i, list) in self.adj.iter().enumerate() {
            for &(j, w) in list {
                if i < j {
                    out.push((i, j, w));
                }
            }
        }
        out
    }

    fn components(&self) -> Vec<Vec<usize>> {
        let n = self.adj.len();
        let mut seen = vec![false; n];
        let mut comps = Vec::new();
        for s in 0..n {
            if seen[s] {
                continue;
            }
            let mut comp = vec![s];
            seen[s] = true;
            let mut idx = 0;
            while idx < comp.len() {
                let v = comp[idx];
                idx += 1;
                for &(u, _) in &self.adj[v] {
                    if !seen[u] {
                        seen[u] = true;
                        comp.push(u);
                    }
                }
            }
            comp.sort_unstable();
            comps.push(comp);
        }
        comps
    }

    /// The weighted Laplacian L = D - A, N x N.
    pub fn laplacian(&self) -> DMatrix<f64> {
        let n = self.adj.len();
        let mut l = DMatrix::zeros(n, n);
        for (i, list) in self.adj.iter().enumerate() {
            for &(j, w) in list {
                l[(i, j)] -= w;
                l[(i, i)] += w;
            }
        }
        l
    }

    /// Laplacian eigenvalues in ascending order.
    pub fn spectrum(&self) -> Vec<f64> {
        // Eigenvalues alone: the same rotations, without accumulating the vectors.
        let mut ev: Vec<f64> = self.laplacian().symmetric_eigenvalues().iter().cloned().collect();
        ev.sort_by(|a, b| a.total_cmp(b));
        ev
    }

    /// An upper bound on lambda_N in O(edges): Gershgorin's, twice the largest weighted degree.
    pub fn lambda_n_bound(&self) -> f64 {
        self.adj.iter().map(|l| 2.0 * l.iter().map(|&(_, w)| w).sum::<f64>()).fold(0.0, f64::max)
    }

    /// (lambda_2, lambda_N); lambda_2 = 0 for a single player.
    pub fn lambda2_lambda_n(&self) -> (f64, f64) {
        let ev = self.spectrum();
        (ev.get(1).cloned().unwrap_or(0.0), ev.last().cloned().unwrap_or(0.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ring_of_five_spectrum() {
        let (l2, ln) = Graph::ring(5).unwrap().lambda2_lambda_n();
        assert!((l2 - 1.381966).abs() < 1e-6);
        assert!((ln - 3.618034).abs() < 1e-6);
        assert_eq!(Graph::ring(5).unwrap().lambda_n_bound(), 4.0);
        for g in [Graph::star(7).unwrap(), Graph::grid(12, None).unwrap(), Graph::random(30, 0.2, 3).unwrap()] {
            assert!(g.lambda_n_bound() >= g.lambda2_lambda_n().1 - 1e-12);
        }
    }

    #[test]
    fn disconnected_graph_names_components() {
        let err = Graph::from_edges(4, &[(0, 1), (2, 3)], None).unwrap_err();
        assert_eq!(err, GraphError::Disconnected(vec![vec![0, 1], vec![2, 3]]));
        assert!(err.to_string().contains("{1, 2}, {3, 4}"));
    }

    #[test]
    fn bad_edges_are_refused() {
        assert_eq!(Graph::from_edges(3, &[(1, 1)], None).unwrap_err(), GraphError::SelfLoop(2));
        assert_eq!(Graph::from_edges(3, &[(0, 5)], None).unwrap_err(), GraphError::OutOfRange(1, 6, 3));
        assert!(matches!(Graph::from_edges(2, &[(0, 1), (1, 0)], None), Err(GraphError::Duplicate(..))));
        assert!(matches!(Graph::from_edges(2, &[(0, 1)], Some(&[-1.0])), Err(GraphError::BadWeight(..))));
    }

    #[test]
    fn kinds_have_expected_degrees() {
        assert_eq!(Graph::star(6).unwrap().degree(0), 5);
        assert_eq!(Graph::complete(6).unwrap().edges().len(), 15);
        assert_eq!(Graph::grid(6, None).unwrap().edges().len(), 7);
        assert_eq!(Graph::path(4).unwrap().edges().len(), 3);
        let g = Graph::random(12, 0.5, 7).unwrap();
        let again = Graph::random(12, 0.5, 7).unwrap();
        assert_eq!(g.edges(), again.edges());
        assert!(Graph::random(12, 0.0, 7).unwrap_err().to_string().contains("seed 7"));
    }
}
