//! The benchmarks behind `cairn bench`: each suite adds figures to a report, which prints one
//! line per figure and writes the same figures as JSON. Later issues add suites to `SUITES`.

pub mod grasp_planner;
mod mapping;
pub mod pick_place;
mod protocol;
pub mod scanning;
mod sim;
pub mod wall_planner;

use std::time::{Duration, Instant};

use cairn_site_config::SiteConfig;
use serde::Serialize;

/// One measured figure.
#[derive(Debug, Clone, Serialize)]
pub struct Figure {
    /// `<suite>/<what>`, e.g. `protocol/point_cloud_60k/encode`.
    pub name: String,
    pub value: f64,
    pub unit: String,
    /// How it was measured (sample count, input size) and the target where an issue names one.
    pub note: String,
}

#[derive(Debug, Default, Serialize)]
pub struct Report {
    pub figures: Vec<Figure>,
    /// What the figures were measured with: the site every suite starts from (the embedded
    /// default, its `[mapping]` and `[scanning]` stage parameters among it; a suite that varies
    /// one says so in the figure's note), and the machine.
    pub site: Option<SiteConfig>,
    pub cores: usize,
    pub version: String,
}

impl Report {
    pub fn add(&mut self, name: impl Into<String>, value: f64, unit: &str, note: impl Into<String>) {
        let figure = Figure {
            name: name.into(),
            value,
            unit: unit.to_string(),
            note: note.into(),
        };
        println!(
            "{:<48} {:>14.3} {:<8} {}",
            figure.name, figure.value, figure.unit, figure.note
        );
        self.figures.push(figure);
    }
}

/// A grasp planner refusal's stable code, as the rpc would give it.
pub(crate) fn code_of(error: &cairn_grasp_planner::plan::PlanError) -> String {
    use cairn_fabric::RpcRefusal;
    let code: cairn_protocol::messages::RpcCode = error.code();
    code.as_str().to_string()
}

pub use cairn_geometry::stats::percentile;

/// A suite: its name and the function that measures it on a site.
pub type Suite = (&'static str, fn(&SiteConfig, &mut Report) -> anyhow::Result<()>);

pub const SUITES: &[Suite] = &[
    ("protocol", protocol::run),
    ("sim", sim::run),
    ("mapping", mapping::run),
    ("scanning", scanning::run),
    ("scanning_picked", scanning::run_picked),
    ("wall_planner", wall_planner::run),
    ("grasp_planner", grasp_planner::run),
    ("pick_place", pick_place::run),
];

/// Timing of a repeated operation.
#[derive(Debug, Clone, Copy)]
pub struct Timing {
    pub median: Duration,
    pub min: Duration,
    pub samples: usize,
}

/// Runs `op` for at least `budget` (and at least 5 times) after a warm-up, timing each call.
pub fn measure(budget: Duration, mut op: impl FnMut()) -> Timing {
    for _ in 0..3 {
        op();
    }
    let mut times = Vec::new();
    let start = Instant::now();
    while times.len() < 5 || start.elapsed() < budget {
        let t = Instant::now();
        op();
        times.push(t.elapsed());
    }
    times.sort();
    Timing {
        median: times[times.len() / 2],
        min: times[0],
        samples: times.len(),
    }
}

/// Runs every suite whose name contains `filter` (all without one) on `site` (the embedded
/// default for the README's figures; another site file to compare parameters).
pub fn run(filter: Option<&str>, site: &SiteConfig) -> anyhow::Result<Report> {
    let mut report = Report {
        site: Some(site.clone()),
        cores: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        version: env!("CARGO_PKG_VERSION").to_string(),
        ..Report::default()
    };
    add_machine_reference(&mut report, "start");
    for (name, suite) in SUITES {
        if filter.is_none_or(|f| name.contains(f)) {
            suite(site, &mut report)?;
        }
    }
    add_machine_reference(&mut report, "end");
    Ok(report)
}

/// The machine's speed, before and after the suites: the same fixed work every run, so that
/// timing figures from different days (or a run on a loaded machine) can be compared. This
/// machine is a VM whose speed has varied by 3× from one day to the next.
fn add_machine_reference(report: &mut Report, when: &str) {
    let timing = measure(Duration::from_millis(500), || {
        std::hint::black_box(reference_work(std::hint::black_box(2_000_000)));
    });
    report.add(
        format!("machine/reference_{when}"),
        timing.median.as_secs_f64() * 1e3,
        "ms",
        format!(
            "fixed work (2M pseudo-random numbers, square roots, a sort of 64k), one core, median of {}; \
             timing figures scale with it",
            timing.samples
        ),
    );
}

/// Work that does not depend on the project's code, so that it stays the same across versions:
/// xorshift draws, square roots and a sort, like the hot loops of ray casting and ICP.
fn reference_work(draws: u64) -> f64 {
    let mut state = 0x9e37_79b9_7f4a_7c15_u64;
    let mut sum = 0.0;
    let mut keep = Vec::with_capacity(65_536);
    for _ in 0..draws {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let x = (state >> 11) as f64 / (1u64 << 53) as f64;
        sum += x.sqrt();
        if keep.len() < 65_536 {
            keep.push(state);
        }
    }
    keep.sort_unstable();
    sum + keep.get(keep.len() / 2).copied().unwrap_or(0) as f64 * 1e-30
}
