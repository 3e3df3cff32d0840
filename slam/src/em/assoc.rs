//! The data-association E-step of [`super::refine`]: which landmark each track is, given the
//! smoothed poses.
//!
//! A track (one robot's landmark) is summarized as the point its observations alone place,
//! `μ_t`, with covariance
//!
//! ```text
//! Σ_t = (Σ_i H_mᵀ Ω_i H_m)⁻¹  +  (1/n) Σ_i G_x Σ_{s_i} G_xᵀ
//! ```
//!
//! the measurement noise averaged down plus the observing poses' marginal uncertainty `Σ_s`
//! (from the E-step) carried through the inverse sensor model's Jacobian `G_x = ∂g/∂x`, *not*
//! averaged down: a robot's pose errors along one pass are strongly correlated, so many
//! sightings from one stretch do not cancel them. A landmark as the other robots see it is the
//! information-weighted fusion of their tracks' summaries, `(μ_L, Σ_L)`, and a track is that
//! landmark if `d² = (μ_t − μ_L)ᵀ (Σ_t + Σ_L)⁻¹ (μ_t − μ_L)` passes the χ² gate with two
//! degrees of freedom.
//!
//! Decisions, per robot and for its tracks in order of their best `d²`:
//! - the nearest landmark within the gate, if every rival within the gate is at least
//!   [`AssociationConfig::ambiguity_margin`] further (MR.CLAM's landmarks stand in tight
//!   groups, and a swap within a group is the error this step exists to undo, so a close
//!   rival means "do not decide"); a runner-up consistent with the nearest one (within the
//!   gate of it) is no rival but the same landmark held twice, which joining resolves;
//! - else the track's current landmark if it is within the gate;
//! - else a landmark of its own (its current one, if no other robot's track is in it).
//!
//! Each landmark takes at most one track of each robot (a robot's tracks are distinct
//! landmarks). Robots are visited in index order and every move is visible to the robots after
//! it, so the halves of a duplicated landmark join instead of swapping places.

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::{Matrix2, Matrix3, Vector2};

use super::{EmConfig, EmProblem, MODEL, TrackKey, fit_point, point_data};
use crate::association::chi2_quantile;

/// Settings of the correspondence step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AssociationConfig {
    /// χ² gate on `d²` (two degrees of freedom).
    pub gate_chi2: f64,
    /// How much nearer than the runner-up the chosen landmark must be [χ² units].
    pub ambiguity_margin: f64,
    /// After EM converges: search moves of single tracks scored by the objective itself
    /// (`local_search`); `None`: none.
    pub local_search: Option<LocalSearchConfig>,
}

impl Default for AssociationConfig {
    fn default() -> Self {
        // 99.9 % of correct pairings pass; a margin of 4 is a likelihood ratio of e² ≈ 7.4.
        Self {
            gate_chi2: chi2_quantile(0.999, 2.0),
            ambiguity_margin: 4.0,
            local_search: Some(LocalSearchConfig::default()),
        }
    }
}

/// Settings of `local_search`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalSearchConfig {
    /// Candidate landmarks for a track lie within this distance of its current one \[m\].
    pub radius_m: f64,
    /// Most moves accepted in one search.
    pub max_moves: usize,
    /// Most Levenberg–Marquardt iterations when a trial re-localizes its robot.
    pub pose_iterations: usize,
    /// Least decrease of the objective a move must bring [χ² units]: 1 is a likelihood ratio
    /// of e^½; without a floor the search trades tracks back and forth for round-off gains.
    pub min_improvement: f64,
    /// Also try splitting a track off into a landmark of its own. Off by default: on MR.CLAM
    /// each robot's small systematic errors make a landmark per robot fit better than the
    /// penalty charges (docs/BENCHMARKS.md), so splits multiply landmarks a user wants once.
    pub splits: bool,
    /// Also try merging two nearby landmarks that no robot holds both of. Default on: a landmark
    /// held twice, each half by several robots, is what single moves cannot undo (moving one
    /// robot's track leaves the other half in place, so the penalty does not fall).
    pub merges: bool,
    /// Also try re-partitioning the tracks of two nearby landmarks between them. Default on:
    /// where two robots' tracks of one landmark sit in its neighbour's, and that neighbour's
    /// other half is held twice, each single move or merge raises the objective on the way
    /// (the poses were bent to fit), and only moving them together shows the better map.
    pub regroups: bool,
}

impl Default for LocalSearchConfig {
    fn default() -> Self {
        // 0.6 m spans MR.CLAM's tightest groups (2–3 landmarks 0.15–0.3 m apart) with room for
        // a robot's residual error; further apart, the gated step above already decides.
        Self {
            radius_m: 0.6,
            max_moves: 100,
            pose_iterations: 5,
            min_improvement: 1.0,
            splits: false,
            merges: true,
            regroups: true,
        }
    }
}

/// A track's position and covariance from its own observations.
#[derive(Debug, Clone, Copy)]
struct Summary {
    mean: Vector2<f64>,
    covariance: Matrix2<f64>,
}

fn summarize(
    problem: &EmProblem,
    key: TrackKey,
    observations: &[usize],
    pose_covariances: &[Matrix3<f64>],
    config: &EmConfig,
) -> Option<Summary> {
    let robot = &problem.robots[key.robot];
    let data = point_data(problem, observations.iter().map(|&i| (key.robot, i)));
    let start = problem.track_point(key);
    let (mean, information) = fit_point(start, &data, config.huber_k, config.landmark_iterations);
    let noise = information.try_inverse()?;
    let mut from_poses = Matrix2::zeros();
    for &i in observations {
        let o = &robot.observations[i];
        let (g_x, _) = MODEL.inverse_jacobians(&robot.poses[o.pose], &robot.corrected(o));
        from_poses += g_x * pose_covariances[o.pose] * g_x.transpose();
    }
    from_poses /= observations.len() as f64;
    // With track offsets, where a track places its landmark differs from the landmark by its
    // offset as well.
    let offset = config.track_offsets.map_or(0.0, |prior| prior.std_m * prior.std_m);
    let covariance = noise + from_poses + Matrix2::identity() * offset;
    covariance.iter().all(|v| v.is_finite()).then_some(Summary { mean, covariance })
}

/// `dᵀ S⁻¹ d`; `None` when `S` is singular.
fn mahalanobis2(d: &Vector2<f64>, s: &Matrix2<f64>) -> Option<f64> {
    s.try_inverse().map(|inv| (d.transpose() * inv * d)[0])
}

/// Re-estimates `problem.assignment` (see the module docs); returns how many tracks moved.
/// `pose_covariances[r]` is robot r's E-step marginals, `None` for a robot whose trajectory
/// is not fixed (its tracks stay where they are).
pub(crate) fn reassociate(
    problem: &mut EmProblem,
    pose_covariances: &[Option<Vec<Matrix3<f64>>>],
    association: &AssociationConfig,
    config: &EmConfig,
) -> usize {
    let mut observations: BTreeMap<TrackKey, Vec<usize>> = BTreeMap::new();
    for (r, robot) in problem.robots.iter().enumerate() {
        for (i, o) in robot.observations.iter().enumerate() {
            observations.entry(TrackKey { robot: r, track: o.track }).or_default().push(i);
        }
    }
    let summaries: BTreeMap<TrackKey, Summary> = observations
        .iter()
        .filter_map(|(&key, obs)| {
            let covariances = pose_covariances[key.robot].as_ref()?;
            Some((key, summarize(problem, key, obs, covariances, config)?))
        })
        .collect();

    let mut moved = 0;
    for (r, covariances) in pose_covariances.iter().enumerate() {
        if covariances.is_none() {
            continue;
        }
        // Every landmark as the other robots' tracks place it: fused information and vector.
        let mut others: BTreeMap<usize, (Matrix2<f64>, Vector2<f64>)> = BTreeMap::new();
        for (key, &l) in &problem.assignment {
            if key.robot == r {
                continue;
            }
            let Some(s) = summaries.get(key) else { continue };
            let Some(info) = s.covariance.try_inverse() else { continue };
            let entry = others.entry(l).or_insert((Matrix2::zeros(), Vector2::zeros()));
            entry.0 += info;
            entry.1 += info * s.mean;
        }
        let fused: BTreeMap<usize, (Vector2<f64>, Matrix2<f64>)> = others
            .into_iter()
            .filter_map(|(l, (info, vector))| {
                let covariance = info.try_inverse()?;
                Some((l, (covariance * vector, covariance)))
            })
            .collect();

        // Candidates of each of r's tracks, nearest first.
        let mut decisions: Vec<(TrackKey, Vec<(f64, usize)>)> = observations
            .keys()
            .filter(|k| k.robot == r)
            .map(|&key| {
                let mut candidates: Vec<(f64, usize)> = match summaries.get(&key) {
                    None => Vec::new(),
                    Some(s) => fused
                        .iter()
                        .filter_map(|(&l, (mean, covariance))| {
                            let d2 = mahalanobis2(&(s.mean - mean), &(s.covariance + covariance))?;
                            (d2 <= association.gate_chi2).then_some((d2, l))
                        })
                        .collect(),
                };
                candidates.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                (key, candidates)
            })
            .collect();
        decisions.sort_by(|a, b| {
            let best = |c: &[(f64, usize)]| c.first().map_or(f64::INFINITY, |x| x.0);
            best(&a.1).total_cmp(&best(&b.1)).then(a.0.cmp(&b.0))
        });

        let mut taken: BTreeSet<usize> = BTreeSet::new();
        for (key, candidates) in decisions {
            let current = problem.assignment[&key];
            let target = if !summaries.contains_key(&key) {
                // Nothing to decide with: it stays (and may share with one of r's tracks).
                current
            } else {
                let open: Vec<&(f64, usize)> = candidates.iter().filter(|c| !taken.contains(&c.1)).collect();
                // A runner-up is a rival only if it is not the same landmark held twice (a
                // duplicate is consistent with the best, and joining one is then right).
                let rival = |best: usize, other: usize| {
                    let ((ma, ca), (mb, cb)) = (&fused[&best], &fused[&other]);
                    mahalanobis2(&(ma - mb), &(ca + cb)).is_none_or(|d2| d2 > association.gate_chi2)
                };
                let clear_best = open.first().filter(|best| {
                    candidates
                        .iter()
                        .filter(|c| c.1 != best.1 && rival(best.1, c.1))
                        .all(|second| second.0 - best.0 >= association.ambiguity_margin)
                });
                if let Some(best) = clear_best {
                    best.1
                } else if open.iter().any(|c| c.1 == current)
                    || (!fused.contains_key(&current) && !taken.contains(&current))
                {
                    // Its own landmark still fits, or is its alone.
                    current
                } else {
                    problem.landmarks.push(summaries[&key].mean);
                    problem.track_offsets.remove(&key);
                    problem.landmarks.len() - 1
                }
            };
            if target != current {
                moved += 1;
                problem.assignment.insert(key, target);
            }
            taken.insert(target);
        }
    }
    moved
}

/// Hard-EM local search over correspondences, scored by the objective itself: a track's move
/// to a nearby landmark (swapping with the robot's own track there, if it has one), or, with
/// [`LocalSearchConfig::splits`], out to a landmark of its own, is tried by re-estimating the
/// landmarks and re-localizing the robot (the E- and M-steps restricted to what the move
/// touches); with [`LocalSearchConfig::merges`], so is joining two nearby landmarks that no
/// robot holds both of, re-localizing every robot holding either. A move is kept if it lowers
///
/// ```text
/// J = cost + λ · (number of landmarks),   λ = 2 ln n   (n observations)
/// ```
///
/// — the Bayesian information criterion (Schwarz 1978) in the cost's χ² units, two parameters
/// per landmark — so a merge must explain the data nearly as well with one landmark fewer and
/// a split must pay for its extra one. This is what the gated step cannot do: when several of
/// one robot's tracks are consistently wrong within a tight group, its E-step bends its poses
/// to fit them and every single track then agrees with its wrong landmark; only trying the
/// move *with* the poses re-optimized shows the better explanation. Best improvement per
/// robot, robots in turn, then the best merge, then the best re-partition of two nearby
/// landmarks ([`LocalSearchConfig::regroups`]), until no move helps; returns the moves kept.
pub(crate) fn local_search(problem: &mut EmProblem, search: &LocalSearchConfig, config: &EmConfig) -> usize {
    let (objective, settle_config) = search_objective(problem, search, config);
    let mut moves = 0;
    while moves < search.max_moves {
        let mut improved = false;
        for r in 0..problem.robots.len() {
            if moves >= search.max_moves {
                break;
            }
            let mut base = problem.clone();
            let all: Vec<usize> = (0..base.landmarks.len()).collect();
            settle(&mut base, &[r], &all, &settle_config);
            let base_objective = objective(&base);
            let mut best: Option<(f64, EmProblem)> = None;
            let tracks: Vec<(TrackKey, usize)> =
                base.assignment.iter().filter(|(k, _)| k.robot == r).map(|(k, &l)| (*k, l)).collect();
            let robot_in: BTreeMap<usize, TrackKey> = tracks.iter().map(|&(k, l)| (l, k)).collect();
            let shared = |l: usize| base.assignment.iter().filter(|&(_, &m)| m == l).count() > 1;
            for &(key, current) in &tracks {
                let here = base.landmarks[current];
                let mut targets: Vec<Option<usize>> = base
                    .assignment
                    .values()
                    .copied()
                    .filter(|&l| l != current && (base.landmarks[l] - here).norm() <= search.radius_m)
                    .map(Some)
                    .collect();
                targets.sort_unstable();
                targets.dedup();
                if search.splits && shared(current) {
                    targets.push(None);
                }
                for target in targets {
                    let mut trial = base.clone();
                    let touched = match target {
                        Some(l) => {
                            trial.assignment.insert(key, l);
                            if let Some(&other) = robot_in.get(&l) {
                                trial.assignment.insert(other, current);
                            }
                            [current, l]
                        }
                        None => {
                            trial.landmarks.push(here);
                            trial.assignment.insert(key, trial.landmarks.len() - 1);
                            [current, trial.landmarks.len() - 1]
                        }
                    };
                    settle(&mut trial, &[r], &touched, &settle_config);
                    let value = objective(&trial);
                    if value < base_objective - search.min_improvement
                        && best.as_ref().is_none_or(|(b, _)| value < *b)
                    {
                        best = Some((value, trial));
                    }
                }
            }
            if let Some((_, better)) = best {
                *problem = better;
                moves += 1;
                improved = true;
            }
        }
        if moves < search.max_moves
            && search.merges
            && let Some(better) = best_merge(problem, search, &settle_config, &objective)
        {
            *problem = better;
            moves += 1;
            improved = true;
        }
        if moves < search.max_moves
            && search.regroups
            && let Some(better) = best_regroup(problem, search, &settle_config, &objective)
        {
            *problem = better;
            moves += 1;
            improved = true;
        }
        if !improved {
            break;
        }
    }
    moves
}

/// The local search's objective `J` for `problem` (its BIC charge depends on the number of
/// observations only) and the configuration its trials settle with.
fn search_objective<'a>(
    problem: &EmProblem,
    search: &LocalSearchConfig,
    config: &'a EmConfig,
) -> (impl Fn(&EmProblem) -> f64 + 'a, EmConfig) {
    let observations: usize = problem.robots.iter().map(|r| r.observations.len()).sum();
    let penalty = 2.0 * (observations.max(1) as f64).ln();
    let objective =
        move |p: &EmProblem| super::cost(p, config).total() + penalty * super::used_landmarks(p) as f64;
    (objective, EmConfig { pose_iterations: search.pose_iterations, ..*config })
}

/// One step of the local search's re-partition move alone ([`best_regroup`]); whether it
/// found one that lowers the objective.
#[cfg(test)]
pub(super) fn regroup_once(problem: &mut EmProblem, search: &LocalSearchConfig, config: &EmConfig) -> bool {
    let (objective, settle_config) = search_objective(problem, search, config);
    match best_regroup(problem, search, &settle_config, &objective) {
        Some(better) => {
            *problem = better;
            true
        }
        None => false,
    }
}

/// The E- and M-steps restricted to what a move touches: the landmarks `touched` and the poses
/// of `robots`; the rest stays at the EM optimum the search started from.
fn settle(p: &mut EmProblem, robots: &[usize], touched: &[usize], config: &EmConfig) {
    super::map_some_landmarks(p, config, touched);
    for &r in robots {
        super::localize(p, r, config);
    }
    super::map_some_landmarks(p, config, touched);
}

/// The best merge of two nearby landmarks that no robot holds both of (see [`local_search`]):
/// every track of one joins the other, and every robot holding either is re-localized.
fn best_merge(
    problem: &EmProblem,
    search: &LocalSearchConfig,
    settle_config: &EmConfig,
    objective: &impl Fn(&EmProblem) -> f64,
) -> Option<EmProblem> {
    let mut holders: BTreeMap<usize, BTreeSet<usize>> = BTreeMap::new();
    for (key, &l) in &problem.assignment {
        holders.entry(l).or_default().insert(key.robot);
    }
    let mut best: Option<(f64, EmProblem)> = None;
    let landmarks: Vec<usize> = holders.keys().copied().collect();
    for (i, &a) in landmarks.iter().enumerate() {
        for &b in &landmarks[i + 1..] {
            let (ha, hb) = (&holders[&a], &holders[&b]);
            if (problem.landmarks[a] - problem.landmarks[b]).norm() > search.radius_m || !ha.is_disjoint(hb) {
                continue;
            }
            let robots: BTreeSet<usize> = ha.union(hb).copied().collect();
            let placed: Vec<(TrackKey, usize)> =
                problem.assignment.iter().filter(|&(_, &l)| l == b).map(|(key, _)| (*key, a)).collect();
            keep_better(
                &mut best,
                settled_change(problem, &robots, &[a, b], &placed, settle_config, objective),
                search,
            );
        }
    }
    best.map(|(_, p)| p)
}

/// What moving the tracks `placed` to their landmarks changes the objective by, and the
/// problem after it, both settled the same way (the landmarks `touched`, the poses of
/// `robots`), so that the comparison charges the move alone.
fn settled_change(
    problem: &EmProblem,
    robots: &BTreeSet<usize>,
    touched: &[usize],
    placed: &[(TrackKey, usize)],
    settle_config: &EmConfig,
    objective: &impl Fn(&EmProblem) -> f64,
) -> (f64, EmProblem) {
    let robots: Vec<usize> = robots.iter().copied().collect();
    let mut base = problem.clone();
    settle(&mut base, &robots, touched, settle_config);
    let base_objective = objective(&base);
    let mut trial = base;
    for &(key, l) in placed {
        trial.assignment.insert(key, l);
    }
    settle(&mut trial, &robots, touched, settle_config);
    (objective(&trial) - base_objective, trial)
}

/// Keeps `candidate` in `best` if it lowers the objective by the search's least improvement and
/// more than `best` does.
fn keep_better(best: &mut Option<(f64, EmProblem)>, candidate: (f64, EmProblem), search: &LocalSearchConfig) {
    if candidate.0 < -search.min_improvement && best.as_ref().is_none_or(|(c, _)| candidate.0 < *c) {
        *best = Some(candidate);
    }
}

/// How many of the cheapest re-partitions, judged with the landmarks refitted but no robot
/// re-localized, [`best_regroup`] settles in full.
const REGROUPS_SETTLED: usize = 4;

/// A re-partition of a pair of landmarks' tracks, as [`best_regroup`] screens it.
struct Regroup {
    /// The objective with the pair's landmarks refitted and the poses held.
    screened: f64,
    /// The two landmarks.
    pair: [usize; 2],
    /// Each track of the pair and the landmark of the two it goes to.
    placed: Vec<(TrackKey, usize)>,
}

/// The best re-partition of two nearby landmarks' tracks between them (see
/// [`LocalSearchConfig::regroups`]). Every way to place each robot's tracks of the pair — one
/// track in either landmark, or two in either order; a pair with a robot holding more than two,
/// or with more than 12 robots, is skipped — is
/// screened with the two landmarks refitted and the poses held, which costs one evaluation of
/// the objective each; the [`REGROUPS_SETTLED`] cheapest are then settled in full (every robot
/// holding a track of the pair re-localized) and compared with the pair settled as it is, each
/// also with either side joined to a nearby third landmark no robot of it holds.
fn best_regroup(
    problem: &EmProblem,
    search: &LocalSearchConfig,
    settle_config: &EmConfig,
    objective: &impl Fn(&EmProblem) -> f64,
) -> Option<EmProblem> {
    let mut members: BTreeMap<usize, Vec<TrackKey>> = BTreeMap::new();
    for (key, &l) in &problem.assignment {
        members.entry(l).or_default().push(*key);
    }
    let landmarks: Vec<usize> = members.keys().copied().collect();
    let mut screened: Vec<Regroup> = Vec::new();
    let mut scratch = problem.clone();
    for (i, &a) in landmarks.iter().enumerate() {
        for &b in &landmarks[i + 1..] {
            if (problem.landmarks[a] - problem.landmarks[b]).norm() > search.radius_m {
                continue;
            }
            let mut by_robot: BTreeMap<usize, Vec<TrackKey>> = BTreeMap::new();
            for key in members[&a].iter().chain(&members[&b]) {
                by_robot.entry(key.robot).or_default().push(*key);
            }
            if by_robot.values().any(|tracks| tracks.len() > 2) || by_robot.len() > 12 {
                continue;
            }
            let robots: Vec<&Vec<TrackKey>> = by_robot.values().collect();
            for choice in 0u32..(1 << robots.len()) {
                let mut placed = Vec::new();
                for (bit, tracks) in robots.iter().enumerate() {
                    let flip = choice >> bit & 1 == 1;
                    match tracks.as_slice() {
                        [only] => placed.push((*only, if flip { b } else { a })),
                        [first, second] => {
                            let (x, y) = if flip { (b, a) } else { (a, b) };
                            placed.push((*first, x));
                            placed.push((*second, y));
                        }
                        _ => unreachable!("at most two tracks per robot"),
                    }
                }
                // The partition as it is, or with the two landmarks' names exchanged, or a side
                // left empty (a merge, which `best_merge` tries).
                let swapped = |l: usize| if l == a { b } else { a };
                if placed.iter().all(|(_, l)| *l == a)
                    || placed.iter().all(|(_, l)| *l == b)
                    || placed.iter().all(|(key, l)| problem.assignment[key] == *l)
                    || placed.iter().all(|(key, l)| problem.assignment[key] == swapped(*l))
                {
                    continue;
                }
                // Screened in one scratch copy, put back afterwards: the refit touches only the
                // pair's two landmarks and its tracks' assignments and offsets.
                let landmarks_before = [scratch.landmarks[a], scratch.landmarks[b]];
                let tracks_before: Vec<(TrackKey, usize, Option<Vector2<f64>>)> = placed
                    .iter()
                    .map(|(key, _)| (*key, scratch.assignment[key], scratch.track_offsets.get(key).copied()))
                    .collect();
                for &(key, l) in &placed {
                    scratch.assignment.insert(key, l);
                }
                super::map_some_landmarks(&mut scratch, settle_config, &[a, b]);
                screened.push(Regroup { screened: objective(&scratch), pair: [a, b], placed });
                [scratch.landmarks[a], scratch.landmarks[b]] = landmarks_before;
                for (key, l, offset) in tracks_before {
                    scratch.assignment.insert(key, l);
                    match offset {
                        Some(kept) => scratch.track_offsets.insert(key, kept),
                        None => scratch.track_offsets.remove(&key),
                    };
                }
            }
        }
    }
    screened.sort_by(|x, y| x.screened.total_cmp(&y.screened));
    let mut best: Option<(f64, EmProblem)> = None;
    let mut consider = |robots: &BTreeSet<usize>, touched: &[usize], placed: &[(TrackKey, usize)]| {
        keep_better(
            &mut best,
            settled_change(problem, robots, touched, placed, settle_config, objective),
            search,
        );
    };
    for Regroup { pair: [a, b], placed, .. } in screened.into_iter().take(REGROUPS_SETTLED) {
        let robots: BTreeSet<usize> = placed.iter().map(|(key, _)| key.robot).collect();
        consider(&robots, &[a, b], &placed);
        // The re-partition may leave one side a half of a third landmark nearby, which it
        // then pays to join: a regroup and a merge together (each alone can raise the
        // objective, the first by the landmark held twice).
        for side in [a, b].into_iter().filter(|_| search.merges) {
            let moved: Vec<TrackKey> =
                placed.iter().filter(|(_, l)| *l == side).map(|(key, _)| *key).collect();
            let side_robots: BTreeSet<usize> = moved.iter().map(|key| key.robot).collect();
            if moved.is_empty() {
                continue;
            }
            for &c in landmarks.iter().filter(|&&c| c != a && c != b) {
                let c_robots: BTreeSet<usize> = members[&c].iter().map(|key| key.robot).collect();
                if (problem.landmarks[side] - problem.landmarks[c]).norm() > search.radius_m
                    || !side_robots.is_disjoint(&c_robots)
                {
                    continue;
                }
                let joined: Vec<(TrackKey, usize)> =
                    placed.iter().map(|&(key, l)| (key, if l == side { c } else { l })).collect();
                let all: BTreeSet<usize> = robots.union(&c_robots).copied().collect();
                consider(&all, &[a, b, c], &joined);
            }
        }
    }
    best.map(|(_, p)| p)
}
