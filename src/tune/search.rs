//! The search: one job per (L, starting point), each a Nelder-Mead (argmin) in the continuous
//! coordinates, restarted from its best point with a smaller simplex until its share of the
//! budget is spent. Jobs run in parallel; each job is sequential and deterministic, so the whole
//! search is too, whatever the thread timing, unless the time limit stops it.

use std::collections::HashMap;
use std::sync::Mutex;

use argmin::core::{CostFunction, Executor, State};
use argmin::solver::neldermead::NelderMead;

use super::objective::{Outcome, Problem};
use super::space::Params;
use super::{parallel_map, TuneError};

/// A job's first simplex spans a factor e^0.7 = 2 along each coordinate; restarts halve it.
const FIRST_STEP: f64 = 0.7;
const LAST_STEP: f64 = 0.02;
/// Nelder-Mead stops when its vertices' costs agree to this many bits.
const SD_TOLERANCE: f64 = 0.5;
/// What a point costs once the job's budget is spent: above every failure, and small enough that
/// the simplex's spread of costs stays finite.
const SPENT: f64 = 1e15;

/// What a job does with its budget.
#[derive(Debug, Clone)]
pub enum JobKind {
    /// Evaluate these points in order (the exploration).
    Sample(Vec<Vec<f64>>),
    /// Nelder-Mead from this point, with restarts.
    Descend(Vec<f64>),
}

#[derive(Debug, Clone)]
pub struct Job {
    pub levels: u32,
    /// Where it started: "halton", "theory", "stability", "given" or "explored".
    pub start_name: &'static str,
    pub kind: JobKind,
    /// Simulations this job may run.
    pub budget: usize,
}

/// One evaluated point, in the order its job made it.
#[derive(Debug, Clone)]
pub struct Entry {
    pub job: usize,
    pub seq: usize,
    pub outcome: Outcome,
}

struct JobState {
    left: usize,
    cache: HashMap<Vec<u64>, f64>,
    entries: Vec<Outcome>,
    error: Option<TuneError>,
}

struct JobCost<'p, 'a> {
    prob: &'p Problem<'a>,
    levels: u32,
    state: Mutex<JobState>,
}

impl JobCost<'_, '_> {
    fn eval(&self, u: &[f64]) -> f64 {
        let p = self.prob.space.decode(u, self.levels);
        let key = p.key();
        let mut st = self.state.lock().expect("one thread per job");
        if let Some(c) = st.cache.get(&key) {
            return *c;
        }
        if st.left < self.prob.evaluation_runs() || st.error.is_some() || self.prob.out_of_time() {
            return SPENT;
        }
        match self.prob.evaluate(&p) {
            Ok(o) => {
                st.left = st.left.saturating_sub(o.runs);
                let c = o.cost;
                st.cache.insert(key, c);
                st.entries.push(o);
                c
            }
            Err(e) => {
                st.error = Some(e);
                SPENT
            }
        }
    }
}

struct Ref<'j, 'p, 'a>(&'j JobCost<'p, 'a>);

impl CostFunction for Ref<'_, '_, '_> {
    type Param = Vec<f64>;
    type Output = f64;
    fn cost(&self, u: &Self::Param) -> Result<f64, argmin::core::Error> {
        Ok(self.0.eval(u))
    }
}

fn simplex(center: &[f64], step: f64) -> Vec<Vec<f64>> {
    let mut out = vec![center.to_vec()];
    for i in 0..center.len() {
        let mut v = center.to_vec();
        v[i] += step;
        out.push(v);
    }
    out
}

/// Nelder-Mead from `center` until it converges; returns its best point and cost.
fn descend(cost: &JobCost, center: &[f64], step: f64) -> Result<(Vec<f64>, f64), TuneError> {
    let left = cost.state.lock().expect("one thread per job").left;
    let solver = NelderMead::new(simplex(center, step)).with_sd_tolerance(SD_TOLERANCE).map_err(|e| TuneError::Optimiser(e.to_string()))?;
    let res = Executor::new(Ref(cost), solver)
        .configure(|s| s.max_iters(left as u64 + 10))
        .run()
        .map_err(|e| TuneError::Optimiser(e.to_string()))?;
    let st = res.state();
    let best = st.get_best_param().cloned().unwrap_or_else(|| center.to_vec());
    Ok((best, st.get_best_cost()))
}

fn run_job(prob: &Problem, job: &Job) -> Result<Vec<Outcome>, TuneError> {
    let cost = JobCost {
        prob,
        levels: job.levels,
        state: Mutex::new(JobState { left: job.budget, cache: HashMap::new(), entries: Vec::new(), error: None }),
    };
    let need = prob.evaluation_runs();
    // Runs left to this job, none once the time limit passed.
    let left = |c: &JobCost| if prob.out_of_time() { 0 } else { c.state.lock().expect("one thread per job").left };
    match &job.kind {
        JobKind::Sample(points) => {
            for u in points.iter().take_while(|_| left(&cost) >= need) {
                cost.eval(u);
            }
        }
        JobKind::Descend(start) => {
            let (mut center, mut step) = (start.clone(), FIRST_STEP);
            let mut best = cost.eval(&center);
            while prob.space.dim() > 0 && step >= LAST_STEP && left(&cost) >= need {
                let (p, c) = descend(&cost, &center, step)?;
                // A restart that found nothing better looks closer; one that did looks around it again.
                if c < best {
                    (center, best) = (p, c);
                } else {
                    step *= 0.5;
                }
            }
        }
    }
    let st = cost.state.into_inner().expect("one thread per job");
    match st.error {
        Some(e) => Err(e),
        None => Ok(st.entries),
    }
}

/// Runs `jobs` on `threads` threads; their points come back in (job, sequence) order, job
/// numbers counting from `first`.
pub fn run(prob: &Problem, jobs: &[Job], first: usize, threads: usize) -> Result<Vec<Entry>, TuneError> {
    let results = parallel_map(jobs, threads, |job| run_job(prob, job));
    let mut archive = Vec::new();
    for (j, r) in results.into_iter().enumerate() {
        for (seq, outcome) in r?.into_iter().enumerate() {
            archive.push(Entry { job: first + j, seq, outcome });
        }
    }
    Ok(archive)
}

/// Share of the search budget the exploration gets.
const EXPLORE_SHARE: f64 = 0.3;
/// Nelder-Mead jobs started from the exploration's best points, per L.
const FROM_EXPLORED: usize = 2;

/// The L values worth descending in: those whose explored best is within [`L_SLACK`] of the best
/// over all L (every L when nothing explored was feasible). A message with more levels costs
/// more bits while the dynamics, not the quantizer, bound the ticks, so this is usually L = 1.
fn promising(archive: &[Entry], levels: &[u32]) -> Vec<u32> {
    let best = |l: u32| {
        archive.iter().map(|e| &e.outcome).filter(|o| o.params.levels == l && o.feasible()).map(|o| o.cost).fold(f64::INFINITY, f64::min)
    };
    let overall = levels.iter().map(|&l| best(l)).fold(f64::INFINITY, f64::min);
    if !overall.is_finite() {
        return levels.to_vec();
    }
    levels.iter().copied().filter(|&l| best(l) <= L_SLACK * overall).collect()
}

/// How much costlier than the best L another L's exploration may be and still be descended in.
const L_SLACK: f64 = 1.2;

/// The whole search: an even exploration for each L, then Nelder-Mead in the promising L from
/// the given starting points and from the exploration's best. Returns every job and every point evaluated.
pub fn search(
    prob: &Problem,
    starts: &[(&'static str, Params)],
    budget: usize,
    threads: usize,
) -> Result<(Vec<Job>, Vec<Entry>), TuneError> {
    let levels = prob.space.levels.clone();
    let each = ((budget as f64 * EXPLORE_SHARE) as usize / levels.len()).max(2);
    let mut jobs: Vec<Job> = if prob.space.dim() == 0 {
        Vec::new()
    } else {
        levels
            .iter()
            .map(|&l| Job { levels: l, start_name: "halton", kind: JobKind::Sample(prob.space.halton(each)), budget: each })
            .collect()
    };
    let mut archive = run(prob, &jobs, 0, threads)?;
    let mut descents = Vec::new();
    for l in promising(&archive, &levels) {
        for (name, p) in starts {
            descents.push(Job { levels: l, start_name: name, kind: JobKind::Descend(prob.space.encode(p)), budget: 0 });
        }
        let mut explored: Vec<&Outcome> = archive.iter().map(|e| &e.outcome).filter(|o| o.params.levels == l).collect();
        explored.sort_by(|a, b| a.cost.total_cmp(&b.cost));
        for o in explored.into_iter().take(FROM_EXPLORED) {
            descents.push(Job { levels: l, start_name: "explored", kind: JobKind::Descend(prob.space.encode(&o.params)), budget: 0 });
        }
    }
    let share = (budget.saturating_sub(prob.runs()) / descents.len().max(1)).max(2);
    for d in &mut descents {
        d.budget = share;
    }
    archive.extend(run(prob, &descents, jobs.len(), threads)?);
    jobs.extend(descents);
    Ok((jobs, archive))
}
