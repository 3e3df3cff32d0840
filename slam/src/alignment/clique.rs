//! Exact maximum cliques of a small undirected graph, for pairwise consistency maximization.
//!
//! Bron–Kerbosch enumeration of maximal cliques with Tomita's pivot (choose the pivot `u`
//! of `P ∪ X` with the most neighbours in `P`, branch only on `P \ N(u)`: Tomita, Tanaka &
//! Takahashi, "The worst-case time complexity for generating all maximal cliques",
//! TCS 2006), plus the branch-and-bound cut `|R| + |P| < best` — a branch that cannot reach
//! the best size found so far is abandoned. The cut keeps cliques *equal* to the best, so the
//! result lists every maximum clique (up to a cap): PCM needs them to tell a unique answer
//! from a tie. Vertex sets are bitsets, so set operations cost `n/64` words.
//!
//! Worst-case time is exponential (the problem is NP-hard), `O(3^{n/3})` for the enumeration;
//! the consistency graphs of PCM have a few hundred vertices at most and are sparse apart
//! from the true cluster, where it takes microseconds to milliseconds (`benches/alignment.rs`).

/// A simple undirected graph on vertices `0..n`, as adjacency bitsets.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Graph {
    n: usize,
    words: usize,
    rows: Vec<u64>,
}

impl Graph {
    /// The graph on `n` vertices with no edges.
    pub fn new(n: usize) -> Self {
        let words = n.div_ceil(64).max(1);
        Self { n, words, rows: vec![0; n * words] }
    }

    /// Number of vertices.
    pub fn len(&self) -> usize {
        self.n
    }

    /// True for the graph without vertices.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Adds the edge `{i, j}`; self-loops are ignored.
    pub fn add_edge(&mut self, i: usize, j: usize) {
        assert!(i < self.n && j < self.n, "edge ({i}, {j}) outside a graph of {} vertices", self.n);
        if i != j {
            self.rows[i * self.words + j / 64] |= 1 << (j % 64);
            self.rows[j * self.words + i / 64] |= 1 << (i % 64);
        }
    }

    /// True when `{i, j}` is an edge.
    pub fn adjacent(&self, i: usize, j: usize) -> bool {
        self.rows[i * self.words + j / 64] & (1 << (j % 64)) != 0
    }

    fn row(&self, i: usize) -> &[u64] {
        &self.rows[i * self.words..(i + 1) * self.words]
    }
}

/// Every maximum clique of a graph (up to a cap).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MaximumCliques {
    /// Size of the largest clique (0 for the empty graph).
    pub size: usize,
    /// Maximum cliques, each sorted ascending, in the order found (deterministic).
    pub cliques: Vec<Vec<usize>>,
    /// True when more maximum cliques exist than were kept.
    pub truncated: bool,
}

/// All maximum cliques of `graph`, keeping at most `max_kept` of them (≥ 1).
pub fn maximum_cliques(graph: &Graph, max_kept: usize) -> MaximumCliques {
    let mut search = Search {
        graph,
        max_kept: max_kept.max(1),
        best: MaximumCliques { size: 0, cliques: Vec::new(), truncated: false },
    };
    if graph.n > 0 {
        let mut p = vec![0u64; graph.words];
        for v in 0..graph.n {
            p[v / 64] |= 1 << (v % 64);
        }
        let x = vec![0u64; graph.words];
        search.expand(&mut Vec::new(), p, x);
    }
    search.best
}

struct Search<'a> {
    graph: &'a Graph,
    max_kept: usize,
    best: MaximumCliques,
}

fn count(set: &[u64]) -> usize {
    set.iter().map(|w| w.count_ones() as usize).sum()
}

fn intersect(a: &[u64], b: &[u64]) -> Vec<u64> {
    a.iter().zip(b).map(|(x, y)| x & y).collect()
}

fn members(set: &[u64]) -> impl Iterator<Item = usize> + '_ {
    set.iter().enumerate().flat_map(|(w, &word)| {
        let mut bits = word;
        std::iter::from_fn(move || {
            (bits != 0).then(|| {
                let b = bits.trailing_zeros() as usize;
                bits &= bits - 1;
                w * 64 + b
            })
        })
    })
}

impl Search<'_> {
    fn expand(&mut self, r: &mut Vec<usize>, mut p: Vec<u64>, mut x: Vec<u64>) {
        let p_count = count(&p);
        if p_count == 0 {
            if count(&x) == 0 {
                self.report(r);
            }
            return;
        }
        if r.len() + p_count < self.best.size {
            return;
        }
        // Tomita's pivot: the vertex of P ∪ X with the most neighbours in P (lowest index on ties).
        let mut pivot = usize::MAX;
        let mut pivot_degree = 0;
        for u in members(&p).chain(members(&x)) {
            let d = count(&intersect(&p, self.graph.row(u)));
            if pivot == usize::MAX || d > pivot_degree {
                pivot = u;
                pivot_degree = d;
            }
        }
        let pivot_row = self.graph.row(pivot).to_vec();
        let branch: Vec<usize> = members(&p).filter(|&v| pivot_row[v / 64] & (1 << (v % 64)) == 0).collect();
        for v in branch {
            let row = self.graph.row(v);
            r.push(v);
            let (p_v, x_v) = (intersect(&p, row), intersect(&x, row));
            self.expand(r, p_v, x_v);
            r.pop();
            p[v / 64] &= !(1 << (v % 64));
            x[v / 64] |= 1 << (v % 64);
            if r.len() + count(&p) < self.best.size {
                return;
            }
        }
    }

    fn report(&mut self, r: &[usize]) {
        let mut clique = r.to_vec();
        clique.sort_unstable();
        if clique.len() > self.best.size {
            self.best = MaximumCliques { size: clique.len(), cliques: vec![clique], truncated: false };
        } else if clique.len() == self.best.size {
            if self.best.cliques.len() < self.max_kept {
                self.best.cliques.push(clique);
            } else {
                self.best.truncated = true;
            }
        }
    }
}
