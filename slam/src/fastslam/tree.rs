//! The landmark store shared between particles: a persistent (path-copying) complete binary
//! tree keyed by a dense landmark *slot* index, with its nodes in two arenas.
//!
//! # Why a tree
//! FastSLAM's particles differ only in the landmarks they observed since their lineages split;
//! copying a particle on resampling must not copy its N landmark filters. Montemerlo, Thrun,
//! Koller, Wegbreit, "FastSLAM: A factored solution to the simultaneous localization and mapping
//! problem" (AAAI 2002, "Efficient implementation") store each particle's landmarks in a
//! balanced binary tree whose subtrees are shared between particles; an update copies only
//! the root-to-leaf path it changes, so a step costs O(M log N) instead of O(M N). This is
//! "Ben Wegbreit's log-trick" of Thrun's tutorial (`../shared/seeds/000_*.txt`, "The FastSLAM
//! Algorithm": resampling Θ(N) → O(log N)).
//!
//! # Why arenas, not pointers
//! The ME 456 notes (`../shared/seeds/002_*.txt`, "Why doesn't FastSLAM scale?") observe that
//! the tree does not scale *in practice* because of memory locality: nodes created at different
//! times for nearby landmarks end up far apart in memory, so cache and TLB misses dominate. Here
//! - nodes are `u32` indices into two `Vec`s instead of `Rc` pointers (no allocator per node,
//!   no pointer-sized links, no reference-count cache line of its own);
//! - internal nodes and leaves live in separate arenas, so the nodes a lookup walks through are
//!   12 bytes each (two child indices and a reference count; 5 per 64-byte cache line), and
//!   leaves hold the 2×2 Gaussian inline (48 bytes);
//! - slots are assigned in order of first sighting, so landmarks seen together (which are
//!   near each other) are neighbours in the tree and share most of their paths: updating the
//!   k landmarks of one scan copies about `k + depth` nodes, not `k · depth`.
//!
//! # Shape
//! A tree of depth `d` has `2^d` leaf positions; slot `s` is reached by reading the bits of `s`
//! from bit `d − 1` down to bit 0 (0 = left). Depth 0 is a single leaf. Absent subtrees are
//! [`EMPTY`], so sparse slot sets cost nothing. A root whose slot range is too small grows by
//! adding a new root above it (the old tree becomes the left subtree): no rebalancing, ever.
//! A [`Root`] records its depth; the type of a node (internal or leaf) follows from its level.
//!
//! # Sharing and reclamation: reference counts
//! Every node counts the references to it (from internal nodes and from [`Root`]s). Writing
//! slot `s` walks down from the root: a node with count 1 reached through nodes with count 1
//! belongs to this root alone and is **modified in place**; the first node with count > 1 and
//! everything below it on the path is **copied** (the copy references the untouched sibling,
//! whose count goes up). Updating one landmark of a tree shared with any other root therefore
//! allocates exactly `depth + 1` nodes, and repeated updates of a path a particle already owns
//! (between two resamplings) allocate nothing. Releasing a root decrements its count and frees
//! (onto per-arena free lists) every node whose count drops to zero.
//!
//! Reference counting was chosen over periodic mark-compact collection because (a) it frees
//! garbage the moment it appears, so the live size — what [`TreeStats`] reports — is exact at
//! every step with no tuning knob, (b) counts are what make in-place updates safe, and in-place
//! updates remove most allocations in steady state (a particle that survives resampling owns
//! the paths it copied), and (c) the bookkeeping is O(depth) per write, the same order as the
//! copy itself. Measured (`fastslam` bench, M = 100, N = 50,000, 7 observations per step):
//! about 3.7 million nodes allocated over the run, yet the arena never held more than 108,000
//! entries for 105,000 live nodes — garbage is reused at once, no collection pause exists. The
//! cost of reference counting is fragmentation: freed entries are reused in LIFO order, which
//! scatters a particle's nodes. [`LandmarkTree::compact`] restores locality on demand by
//! relocating every live node in depth-first order of the given roots (shared subtrees once);
//! at the bench's sizes (arena ≤ 3 MB, within the caches) compacted and fragmented arenas step
//! equally fast, so the filter never compacts by itself.

use nalgebra::{Matrix2, Vector2};

/// "No subtree": an absent child or an empty tree.
pub const EMPTY: u32 = u32::MAX;

/// Largest supported depth: slots are `u32`.
pub const MAX_DEPTH: u8 = 32;

/// The per-particle estimate of one landmark: the 2×2 EKF of Rao-Blackwellized FastSLAM and
/// its existence counter (Probabilistic Robotics Table 13.3, "τ").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Landmark {
    /// Mean position in the map frame \[m\].
    pub mean: Vector2<f64>,
    /// Covariance of the position \[m²\] (symmetric; a leaf stores its three distinct entries).
    pub cov: Matrix2<f64>,
    /// Existence counter: how much more often the landmark was seen than missed while in view.
    pub existence: i32,
}

/// A leaf: one landmark Gaussian, inline.
#[derive(Debug, Clone, Copy)]
struct Leaf {
    mean: [f64; 2],
    /// `[σ_xx, σ_xy, σ_yy]`.
    cov: [f64; 3],
    existence: i32,
    refs: u32,
}

impl Leaf {
    fn new(lm: &Landmark) -> Self {
        let c = &lm.cov;
        Self {
            mean: [lm.mean.x, lm.mean.y],
            cov: [c[(0, 0)], 0.5 * (c[(0, 1)] + c[(1, 0)]), c[(1, 1)]],
            existence: lm.existence,
            refs: 1,
        }
    }

    fn landmark(&self) -> Landmark {
        let [xx, xy, yy] = self.cov;
        Landmark {
            mean: Vector2::new(self.mean[0], self.mean[1]),
            cov: Matrix2::new(xx, xy, xy, yy),
            existence: self.existence,
        }
    }

    fn same_value(&self, other: &Leaf) -> bool {
        self.mean == other.mean && self.cov == other.cov && self.existence == other.existence
    }
}

/// An internal node: two children (leaves at level 1, internal nodes above) and a count.
#[derive(Debug, Clone, Copy)]
struct Internal {
    children: [u32; 2],
    refs: u32,
}

/// One tree version: the handle a particle owns. It holds one reference to its root node, so it
/// is neither `Copy` nor `Clone`: use [`LandmarkTree::share`] to copy it and
/// [`LandmarkTree::release`] to drop it.
#[derive(Debug, PartialEq, Eq)]
pub struct Root {
    node: u32,
    depth: u8,
}

impl Root {
    /// The empty tree (holds no reference).
    pub const fn empty() -> Self {
        Self { node: EMPTY, depth: 0 }
    }

    /// Depth of the tree: an update path has `depth` internal nodes and one leaf.
    pub fn depth(&self) -> u8 {
        self.depth
    }

    /// True when the tree holds no landmark.
    pub fn is_empty(&self) -> bool {
        self.node == EMPTY
    }
}

/// Counters of the arenas, for tests, benchmarks and memory reports.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TreeStats {
    /// Internal plus leaf nodes currently referenced.
    pub nodes_live: usize,
    /// Internal nodes currently referenced.
    pub internal_live: usize,
    /// Leaves (landmark Gaussians) currently referenced.
    pub leaves_live: usize,
    /// Nodes allocated since construction (a reused free slot counts as an allocation).
    pub nodes_allocated_total: u64,
    /// Nodes freed since construction.
    pub nodes_freed_total: u64,
    /// Arena entries in use or on a free list (the arenas' high-water mark).
    pub arena_len: usize,
    /// Bytes of the live nodes: `internal_live · 12 + leaves_live · 48`.
    pub live_bytes: usize,
}

/// The two node arenas and their free lists; see the [module documentation](self).
#[derive(Debug, Clone, Default)]
pub struct LandmarkTree {
    internals: Vec<Internal>,
    leaves: Vec<Leaf>,
    free_internals: Vec<u32>,
    free_leaves: Vec<u32>,
    allocated_total: u64,
    freed_total: u64,
}

/// Smallest depth whose slot range `0..2^depth` contains `slot`.
fn depth_for(slot: u32) -> u8 {
    (32 - slot.leading_zeros()) as u8
}

impl LandmarkTree {
    /// Empty arenas.
    pub fn new() -> Self {
        Self::default()
    }

    /// Size in bytes of one internal node.
    pub const INTERNAL_BYTES: usize = std::mem::size_of::<Internal>();

    /// Size in bytes of one leaf.
    pub const LEAF_BYTES: usize = std::mem::size_of::<Leaf>();

    /// Current counters.
    pub fn stats(&self) -> TreeStats {
        let internal_live = self.internals.len() - self.free_internals.len();
        let leaves_live = self.leaves.len() - self.free_leaves.len();
        TreeStats {
            nodes_live: internal_live + leaves_live,
            internal_live,
            leaves_live,
            nodes_allocated_total: self.allocated_total,
            nodes_freed_total: self.freed_total,
            arena_len: self.internals.len() + self.leaves.len(),
            live_bytes: internal_live * Self::INTERNAL_BYTES + leaves_live * Self::LEAF_BYTES,
        }
    }

    /// Whether `extra` more nodes can be allocated without exhausting the `u32` index space
    /// ([`EMPTY`] is reserved).
    pub fn has_room_for(&self, extra: usize) -> bool {
        let limit = EMPTY as usize;
        self.internals.len().saturating_add(extra) < limit && self.leaves.len().saturating_add(extra) < limit
    }

    fn alloc_internal(&mut self, node: Internal) -> u32 {
        self.allocated_total += 1;
        if let Some(i) = self.free_internals.pop() {
            self.internals[i as usize] = node;
            i
        } else {
            let i = u32::try_from(self.internals.len())
                .ok()
                .filter(|&i| i != EMPTY)
                .expect("internal arena full");
            self.internals.push(node);
            i
        }
    }

    fn alloc_leaf(&mut self, leaf: Leaf) -> u32 {
        self.allocated_total += 1;
        if let Some(i) = self.free_leaves.pop() {
            self.leaves[i as usize] = leaf;
            i
        } else {
            let i = u32::try_from(self.leaves.len()).ok().filter(|&i| i != EMPTY).expect("leaf arena full");
            self.leaves.push(leaf);
            i
        }
    }

    /// Adds one reference to the node at `level` (0 = leaf).
    fn retain(&mut self, node: u32, level: u8) {
        if node == EMPTY {
        } else if level == 0 {
            self.leaves[node as usize].refs += 1;
        } else {
            self.internals[node as usize].refs += 1;
        }
    }

    /// Drops one reference to the node at `level`, freeing it (and, recursively, its children's
    /// references) when it was the last.
    fn release_node(&mut self, node: u32, level: u8) {
        if node == EMPTY {
            return;
        }
        if level == 0 {
            let leaf = &mut self.leaves[node as usize];
            leaf.refs -= 1;
            if leaf.refs == 0 {
                self.free_leaves.push(node);
                self.freed_total += 1;
            }
            return;
        }
        let n = &mut self.internals[node as usize];
        n.refs -= 1;
        if n.refs == 0 {
            let children = n.children;
            self.free_internals.push(node);
            self.freed_total += 1;
            self.release_node(children[0], level - 1);
            self.release_node(children[1], level - 1);
        }
    }

    /// A second handle on the same tree version (one more reference to its root): O(1).
    pub fn share(&mut self, root: &Root) -> Root {
        self.retain(root.node, root.depth);
        Root { node: root.node, depth: root.depth }
    }

    /// Drops a handle; nodes no other handle reaches are freed.
    pub fn release(&mut self, root: Root) {
        self.release_node(root.node, root.depth);
    }

    /// Builds a tree holding `landmarks[i]` at slot `i` for every `i`, bottom-up: O(n) nodes,
    /// depth `⌈log₂ n⌉`.
    pub fn build(&mut self, landmarks: &[Landmark]) -> Root {
        if landmarks.is_empty() {
            return Root::empty();
        }
        let depth = depth_for(landmarks.len() as u32 - 1);
        let mut level: Vec<u32> = landmarks.iter().map(|lm| self.alloc_leaf(Leaf::new(lm))).collect();
        for _ in 0..depth {
            level = level
                .chunks(2)
                .map(|pair| {
                    let children = [pair[0], pair.get(1).copied().unwrap_or(EMPTY)];
                    self.alloc_internal(Internal { children, refs: 1 })
                })
                .collect();
        }
        debug_assert_eq!(level.len(), 1);
        Root { node: level[0], depth }
    }

    /// The landmark at `slot`, or `None`. O(depth).
    pub fn get(&self, root: &Root, slot: u32) -> Option<Landmark> {
        self.leaf_index(root, slot).map(|i| self.leaves[i as usize].landmark())
    }

    /// Arena index of the leaf at `slot`, or `None`.
    fn leaf_index(&self, root: &Root, slot: u32) -> Option<u32> {
        if root.depth < MAX_DEPTH && slot >> root.depth != 0 {
            return None;
        }
        let mut node = root.node;
        for level in (1..=root.depth).rev() {
            if node == EMPTY {
                return None;
            }
            let bit = ((slot >> (level - 1)) & 1) as usize;
            node = self.internals[node as usize].children[bit];
        }
        (node != EMPTY).then_some(node)
    }

    /// Adds levels above the root until `slot` fits. The old root becomes the left subtree; its
    /// reference moves from the handle to the new node, so its count is unchanged.
    fn grow_to(&mut self, root: &mut Root, slot: u32) {
        let needed = depth_for(slot);
        while root.depth < needed {
            if root.node != EMPTY {
                root.node = self.alloc_internal(Internal { children: [root.node, EMPTY], refs: 1 });
            }
            root.depth += 1;
        }
    }

    /// Stores `landmark` at `slot` (inserting or overwriting); returns true if the slot was
    /// empty. Copies the shared part of the path, modifies the owned part in place: at most
    /// `depth + 1` allocations (plus one per level added when `slot` does not fit).
    pub fn set(&mut self, root: &mut Root, slot: u32, landmark: &Landmark) -> bool {
        self.grow_to(root, slot);
        let mut inserted = false;
        root.node = self.set_at(root.node, root.depth, slot, &Leaf::new(landmark), &mut inserted);
        inserted
    }

    /// Writes `leaf` below `node` (at `level`, for which the caller holds one reference) and
    /// returns the node that replaces `node` in the caller.
    fn set_at(&mut self, node: u32, level: u8, slot: u32, leaf: &Leaf, inserted: &mut bool) -> u32 {
        if level == 0 {
            if node == EMPTY {
                *inserted = true;
                return self.alloc_leaf(*leaf);
            }
            if self.leaves[node as usize].refs == 1 {
                self.leaves[node as usize] = *leaf;
                return node;
            }
            self.release_node(node, 0);
            return self.alloc_leaf(*leaf);
        }
        let bit = ((slot >> (level - 1)) & 1) as usize;
        let owned = if node == EMPTY {
            self.alloc_internal(Internal { children: [EMPTY; 2], refs: 1 })
        } else if self.internals[node as usize].refs == 1 {
            node
        } else {
            // Copy: the copy references both children (retain them first), then the caller's
            // reference to the shared original is dropped (it stays alive: its count was > 1).
            let children = self.internals[node as usize].children;
            self.retain(children[0], level - 1);
            self.retain(children[1], level - 1);
            self.release_node(node, level);
            self.alloc_internal(Internal { children, refs: 1 })
        };
        let child = self.internals[owned as usize].children[bit];
        let new_child = self.set_at(child, level - 1, slot, leaf, inserted);
        self.internals[owned as usize].children[bit] = new_child;
        owned
    }

    /// Removes the landmark at `slot`; returns false (and changes nothing) if it was absent.
    /// Internal nodes left without children are freed, so the tree never holds empty subtrees.
    pub fn remove(&mut self, root: &mut Root, slot: u32) -> bool {
        if self.leaf_index(root, slot).is_none() {
            return false;
        }
        root.node = self.remove_at(root.node, root.depth, slot);
        true
    }

    /// Like [`Self::set_at`] for a removal; the slot is known to be present below `node`.
    fn remove_at(&mut self, node: u32, level: u8, slot: u32) -> u32 {
        if level == 0 {
            self.release_node(node, 0);
            return EMPTY;
        }
        let bit = ((slot >> (level - 1)) & 1) as usize;
        let children = self.internals[node as usize].children;
        if children[1 - bit] == EMPTY && self.subtree_is_single_path(children[bit], level - 1, slot) {
            // The whole subtree is this one landmark: drop the caller's reference instead of
            // copying a path only to free it again.
            self.release_node(node, level);
            return EMPTY;
        }
        let owned = if self.internals[node as usize].refs == 1 {
            node
        } else {
            self.retain(children[0], level - 1);
            self.retain(children[1], level - 1);
            self.release_node(node, level);
            self.alloc_internal(Internal { children, refs: 1 })
        };
        let new_child = self.remove_at(children[bit], level - 1, slot);
        self.internals[owned as usize].children[bit] = new_child;
        owned
    }

    /// True when the subtree at `node` holds nothing but the leaf at `slot`.
    fn subtree_is_single_path(&self, node: u32, level: u8, slot: u32) -> bool {
        let mut node = node;
        for l in (1..=level).rev() {
            let bit = ((slot >> (l - 1)) & 1) as usize;
            let children = self.internals[node as usize].children;
            if children[1 - bit] != EMPTY {
                return false;
            }
            node = children[bit];
        }
        true
    }

    /// Calls `f(slot, landmark)` for every landmark, in increasing slot order. O(size).
    pub fn for_each(&self, root: &Root, mut f: impl FnMut(u32, Landmark)) {
        self.walk(root.node, root.depth, 0, &mut f);
    }

    fn walk(&self, node: u32, level: u8, base: u32, f: &mut impl FnMut(u32, Landmark)) {
        if node == EMPTY {
            return;
        }
        if level == 0 {
            f(base, self.leaves[node as usize].landmark());
            return;
        }
        let children = self.internals[node as usize].children;
        self.walk(children[0], level - 1, base, f);
        self.walk(children[1], level - 1, base | (1 << (level - 1)), f);
    }

    /// Slots whose landmark differs between the two versions (present in one only, or with a
    /// different value), in increasing order. Subtrees the versions share are skipped, so this
    /// costs O(k · depth) for k differing slots when the versions are related by updates.
    pub fn diff(&self, a: &Root, b: &Root, out: &mut Vec<u32>) {
        let depth = a.depth.max(b.depth);
        self.diff_at((a.node, a.depth), (b.node, b.depth), depth, 0, out);
    }

    /// Children at `level − 1` of a node seen at `level`; a root of smaller height `h` seen at a
    /// higher level is the left child of virtual nodes (the shape [`Self::grow_to`] produces).
    fn children_at(&self, (node, height): (u32, u8), level: u8) -> [(u32, u8); 2] {
        if node == EMPTY {
            [(EMPTY, 0); 2]
        } else if height < level {
            [(node, height), (EMPTY, 0)]
        } else {
            let c = self.internals[node as usize].children;
            [(c[0], level - 1), (c[1], level - 1)]
        }
    }

    fn diff_at(&self, a: (u32, u8), b: (u32, u8), level: u8, base: u32, out: &mut Vec<u32>) {
        if a == b || (a.0 == EMPTY && b.0 == EMPTY) {
            return;
        }
        if level == 0 {
            let differs = match (a.0, b.0) {
                (EMPTY, _) | (_, EMPTY) => true,
                (x, y) => !self.leaves[x as usize].same_value(&self.leaves[y as usize]),
            };
            if differs {
                out.push(base);
            }
            return;
        }
        let [a0, a1] = self.children_at(a, level);
        let [b0, b1] = self.children_at(b, level);
        self.diff_at(a0, b0, level - 1, base, out);
        self.diff_at(a1, b1, level - 1, base | (1 << (level - 1)), out);
    }

    /// Recomputes every reference count from `roots` and checks it against the stored counts,
    /// that free-listed nodes are unreachable, and that no internal node is childless.
    /// O(live nodes). For tests and debugging.
    pub fn audit(&self, roots: &[&Root]) -> Result<(), String> {
        let mut internal_refs = vec![0u32; self.internals.len()];
        let mut leaf_refs = vec![0u32; self.leaves.len()];
        let mut stack: Vec<(u32, u8)> = Vec::new();
        for root in roots {
            if root.node == EMPTY {
                continue;
            }
            let counts = if root.depth == 0 { &mut leaf_refs } else { &mut internal_refs };
            counts[root.node as usize] += 1;
            // Visit a node's children only on its first reference: shared subtrees once.
            if counts[root.node as usize] == 1 && root.depth > 0 {
                stack.push((root.node, root.depth));
            }
            while let Some((node, level)) = stack.pop() {
                let children = self.internals[node as usize].children;
                if children == [EMPTY; 2] {
                    return Err(format!("internal node {node} at level {level} has no children"));
                }
                for c in children.into_iter().filter(|&c| c != EMPTY) {
                    if level == 1 {
                        leaf_refs[c as usize] += 1;
                    } else {
                        internal_refs[c as usize] += 1;
                        if internal_refs[c as usize] == 1 {
                            stack.push((c, level - 1));
                        }
                    }
                }
            }
        }
        let mut free_i = vec![false; self.internals.len()];
        for &i in &self.free_internals {
            free_i[i as usize] = true;
        }
        let mut free_l = vec![false; self.leaves.len()];
        for &i in &self.free_leaves {
            free_l[i as usize] = true;
        }
        for (i, n) in self.internals.iter().enumerate() {
            let (want, free) = (internal_refs[i], free_i[i]);
            if free && want != 0 {
                return Err(format!("free internal node {i} is reachable ({want} references)"));
            }
            if !free && n.refs != want {
                return Err(format!("internal node {i}: stored count {} but {want} references", n.refs));
            }
        }
        for (i, n) in self.leaves.iter().enumerate() {
            let (want, free) = (leaf_refs[i], free_l[i]);
            if free && want != 0 {
                return Err(format!("free leaf {i} is reachable ({want} references)"));
            }
            if !free && n.refs != want {
                return Err(format!("leaf {i}: stored count {} but {want} references", n.refs));
            }
        }
        Ok(())
    }

    /// Relocates every live node into fresh arenas in depth-first order of `roots` (each
    /// shared subtree once, at its first visit), rewriting the roots, and drops the free lists.
    /// Afterwards a particle's nodes are contiguous up to what it shares with earlier roots.
    /// O(live nodes); counters other than the arena size are unchanged.
    ///
    /// Every live node must be reachable from `roots` (true for the filter, which passes all
    /// its handles); unreachable nodes are dropped.
    pub fn compact(&mut self, roots: &mut [&mut Root]) {
        let mut internal_map = vec![EMPTY; self.internals.len()];
        let mut leaf_map = vec![EMPTY; self.leaves.len()];
        let mut internals: Vec<Internal> =
            Vec::with_capacity(self.internals.len() - self.free_internals.len());
        let mut leaves: Vec<Leaf> = Vec::with_capacity(self.leaves.len() - self.free_leaves.len());
        for root in roots.iter_mut() {
            root.node = self.relocate(
                root.node,
                root.depth,
                &mut internal_map,
                &mut leaf_map,
                &mut internals,
                &mut leaves,
            );
        }
        self.internals = internals;
        self.leaves = leaves;
        self.free_internals.clear();
        self.free_leaves.clear();
    }

    fn relocate(
        &self,
        node: u32,
        level: u8,
        internal_map: &mut [u32],
        leaf_map: &mut [u32],
        internals: &mut Vec<Internal>,
        leaves: &mut Vec<Leaf>,
    ) -> u32 {
        if node == EMPTY {
            return EMPTY;
        }
        if level == 0 {
            if leaf_map[node as usize] == EMPTY {
                leaf_map[node as usize] = leaves.len() as u32;
                leaves.push(self.leaves[node as usize]);
            }
            return leaf_map[node as usize];
        }
        if internal_map[node as usize] != EMPTY {
            return internal_map[node as usize];
        }
        // Reserve the parent's place first: pre-order keeps a path's nodes adjacent.
        let at = internals.len() as u32;
        internal_map[node as usize] = at;
        internals.push(self.internals[node as usize]);
        let children = self.internals[node as usize].children;
        let c0 = self.relocate(children[0], level - 1, internal_map, leaf_map, internals, leaves);
        let c1 = self.relocate(children[1], level - 1, internal_map, leaf_map, internals, leaves);
        internals[at as usize].children = [c0, c1];
        at
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use std::collections::BTreeMap;

    fn lm(v: f64) -> Landmark {
        Landmark { mean: Vector2::new(v, -v), cov: Matrix2::new(1.0, 0.1, 0.1, 2.0), existence: v as i32 }
    }

    #[test]
    fn node_sizes_are_as_documented() {
        assert_eq!(LandmarkTree::INTERNAL_BYTES, 12);
        assert_eq!(LandmarkTree::LEAF_BYTES, 48);
    }

    #[test]
    fn depth_for_slots() {
        assert_eq!(depth_for(0), 0);
        assert_eq!(depth_for(1), 1);
        assert_eq!(depth_for(2), 2);
        assert_eq!(depth_for(1023), 10);
        assert_eq!(depth_for(1024), 11);
        assert_eq!(depth_for(u32::MAX), 32);
    }

    #[test]
    fn grow_set_get_remove() {
        let mut t = LandmarkTree::new();
        let mut r = Root::empty();
        assert!(t.set(&mut r, 0, &lm(1.0)));
        assert_eq!(r.depth(), 0);
        assert!(t.set(&mut r, 5, &lm(2.0)));
        assert_eq!(r.depth(), 3);
        assert!(!t.set(&mut r, 5, &lm(3.0)));
        assert_eq!(t.get(&r, 0), Some(lm(1.0)));
        assert_eq!(t.get(&r, 5), Some(lm(3.0)));
        assert_eq!(t.get(&r, 4), None);
        assert_eq!(t.get(&r, 8), None);
        assert!(t.set(&mut r, u32::MAX, &lm(4.0)));
        assert_eq!(r.depth(), 32);
        assert_eq!(t.get(&r, u32::MAX), Some(lm(4.0)));
        assert!(t.remove(&mut r, 5));
        assert!(!t.remove(&mut r, 5));
        t.audit(&[&r]).unwrap();
        let mut seen = Vec::new();
        t.for_each(&r, |s, _| seen.push(s));
        assert_eq!(seen, vec![0, u32::MAX]);
        t.release(r);
        assert_eq!(t.stats().nodes_live, 0);
    }

    /// Random operations on several handles, checked against a map per handle and by audit.
    #[test]
    fn random_operations_match_a_reference_model() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut t = LandmarkTree::new();
        let mut roots: Vec<Root> = (0..6).map(|_| Root::empty()).collect();
        let mut model: Vec<BTreeMap<u32, Landmark>> = vec![BTreeMap::new(); 6];
        for step in 0..4000 {
            let k = rng.random_range(0..roots.len());
            let slot = rng.random_range(0..300u32);
            match rng.random_range(0..10) {
                0..=4 => {
                    let v = lm(step as f64);
                    assert_eq!(t.set(&mut roots[k], slot, &v), model[k].insert(slot, v).is_none());
                }
                5..=6 => assert_eq!(t.remove(&mut roots[k], slot), model[k].remove(&slot).is_some()),
                7 => {
                    // Resampling-like copy of one handle over another.
                    let src = rng.random_range(0..roots.len());
                    let copy = t.share(&roots[src]);
                    let old = std::mem::replace(&mut roots[k], copy);
                    t.release(old);
                    model[k] = model[src].clone();
                }
                8 => {
                    let other = rng.random_range(0..roots.len());
                    let mut d = Vec::new();
                    t.diff(&roots[k], &roots[other], &mut d);
                    let mut want: Vec<u32> = model[k]
                        .keys()
                        .chain(model[other].keys())
                        .copied()
                        .filter(|s| model[k].get(s) != model[other].get(s))
                        .collect();
                    want.sort_unstable();
                    want.dedup();
                    assert_eq!(d, want);
                }
                _ => {
                    let mut refs: Vec<&mut Root> = roots.iter_mut().collect();
                    t.compact(&mut refs);
                }
            }
            if step % 97 == 0 {
                let refs: Vec<&Root> = roots.iter().collect();
                t.audit(&refs).unwrap();
            }
        }
        for (root, m) in roots.iter().zip(&model) {
            let mut got = BTreeMap::new();
            t.for_each(root, |s, v| {
                got.insert(s, v);
            });
            assert_eq!(&got, m);
        }
        for r in roots {
            t.release(r);
        }
        assert_eq!(t.stats().nodes_live, 0);
        let s = t.stats();
        assert_eq!(s.nodes_allocated_total, s.nodes_freed_total);
    }
}
