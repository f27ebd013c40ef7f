//! `cairn demo`'s report: what the mission did, read back from its journal (the same record a
//! restarted sequencer resumes from), written next to the recording as `report.json`,
//! `report.md` and the as-built wall as meshes (`as_built.obj`, one named object per stone, and
//! `as_built.ply`), site frame, metres.
//!
//! The wall is measured as the mission knows it: the scanned models at their refined poses,
//! against the design. No truth of the twin is read: a real site's report is made the same way.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use cairn_geometry::Mesh;
use cairn_geometry::convert::isometry_from_pose;
use cairn_geometry::raster::{Image, OrthoView, Shape, render};
use cairn_geometry::stats::percentile;
use cairn_mission::cycle::{self, CYCLE_EVENT, StoneCycle};
use cairn_mission::journal::Journal;
use cairn_mission::sequencer::MissionReport;
use cairn_protocol::messages::{Design, PointCloud};
use cairn_protocol::wall_plan::{BuiltStone, Ground, PlanNextRequest};
use cairn_site_config::{InventoryConfig, SiteConfig};
use cairn_wall_planner::as_built::{self, AsBuiltStone, FaceCell, FaceMap, WallMeasures};
use cairn_wall_planner::stability::{self, Stability};
use cairn_wall_planner::{Face, Wall};
use nalgebra::{Unit, Vector3};
use serde::Serialize;

/// How long the run took: site time from the sequencer's start to its stop, and the wall
/// clock from the demo's start (the services' start-up included) to the report.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct RunTimes {
    pub machine_s: f64,
    pub wall_clock_s: f64,
}

/// Means and spreads of the per-stone figures.
#[derive(Debug, Clone, Serialize)]
pub struct CycleSummary {
    pub plan_ms_median: f64,
    pub plan_ms_p95: f64,
    pub grasp_ms_median: f64,
    pub grasp_ms_p95: f64,
    pub cycle_site_s_mean: f64,
    pub cycle_wall_s_mean: f64,
    /// How far the stones settled from their plans (refined pose − planned pose), m.
    pub settled_shift_m_mean: f64,
    pub settled_shift_m_max: f64,
    /// Share of the placements whose journalled pose is mapping's refinement.
    pub refined_share: f64,
    /// Placements whose plan was made ahead, while the stone before was carried (`pipelined`),
    /// and the cycles of those and of the others (planned after the stone before was
    /// refined), mean s of machine time and of wall clock (NaN where there are none).
    pub pipelined: usize,
    pub cycle_site_s_mean_pipelined: f64,
    pub cycle_wall_s_mean_pipelined: f64,
    pub cycle_site_s_mean_not_pipelined: f64,
    pub cycle_wall_s_mean_not_pipelined: f64,
}

/// The wall's figures against the design (lengths m, NaN as null where nothing was built).
#[derive(Debug, Clone, Serialize)]
pub struct WallFigures {
    pub mean_height_m: f64,
    pub share_at_height: f64,
    pub face_deviation_mean_m: f64,
    pub face_deviation_p95_m: f64,
    pub hole_share: f64,
    pub void_ratio: f64,
    pub on_two_share: f64,
}

impl From<&WallMeasures> for WallFigures {
    fn from(m: &WallMeasures) -> Self {
        WallFigures {
            mean_height_m: m.mean_height,
            share_at_height: m.share_at_height,
            face_deviation_mean_m: m.face_deviation_mean,
            face_deviation_p95_m: m.face_deviation_p95,
            hole_share: m.hole_share,
            void_ratio: m.void_ratio,
            on_two_share: m.on_two_share,
        }
    }
}

/// Does the wall stand, as the mission knows it (models at refined poses, on mapping's last
/// map, every stone free): the largest moves in a settle and in pushes of `shake_g` along and
/// across the wall, m, and the stones that fell in them.
#[derive(Debug, Clone, Serialize)]
pub struct StabilityFigures {
    /// The settle's simulated time, s; a fall is a move over `fallen_m` or a turn over `fallen_deg`.
    pub settle_s: f64,
    pub fallen_m: f64,
    pub fallen_deg: f64,
    pub settle_m: f64,
    pub settle_worst: Option<String>,
    pub shake_m: f64,
    pub shake_worst: Option<String>,
    pub shake_g: f64,
    pub fallen: Vec<String>,
    /// Placed stones left out of the judge: not refined, their journalled poses the plan's,
    /// not where they lie (a model where the stone is not falls through its neighbours).
    pub unrefined: Vec<String>,
}

impl StabilityFigures {
    fn new(s: Stability, params: &cairn_site_config::StabilityParams) -> Self {
        StabilityFigures {
            settle_s: params.settle_s,
            fallen_m: params.fallen_m,
            fallen_deg: params.fallen_deg,
            settle_m: s.settle_m,
            settle_worst: s.settle_worst,
            shake_m: s.shake_m,
            shake_worst: s.shake_worst,
            shake_g: s.shake_g,
            fallen: s.fallen,
            unrefined: Vec::new(),
        }
    }
}

/// `report.json`.
#[derive(Debug, Clone, Serialize)]
pub struct DemoReport {
    pub site: String,
    /// Why the mission stopped: its stable code, and in words.
    pub stopped_code: String,
    pub stopped_message: String,
    /// Stones the site file gives the twin (none for a real site's stock).
    pub stones_available: Option<u32>,
    pub stones_scanned: u32,
    pub stones_placed: u32,
    /// This run's outcomes by code (`scanned`, `placed`, `no_grasp`, `motion_<code>`, ...).
    pub counts: BTreeMap<String, u64>,
    /// The journal's events by kind, over every run on it.
    pub journal_events: BTreeMap<String, u64>,
    /// Each placement in order (from the journal: earlier runs on it included).
    pub stones: Vec<StoneCycle>,
    pub cycle: Option<CycleSummary>,
    /// As the mission knows the wall (models at refined poses); none for a mesh design.
    pub wall: Option<WallFigures>,
    /// None when nothing was placed or there was no map to judge it on.
    pub stability: Option<StabilityFigures>,
    pub times: RunTimes,
    /// What the report does not measure yet, so that nobody reads an absence as a zero.
    pub not_measured: Vec<String>,
    /// The files written, relative to the report's folder.
    pub files: Vec<String>,
}

/// Reads the journal at `journal_path` and writes the report and the meshes into `out`; the
/// viewer's `run.rrd` there is listed when it exists. `ground` is mapping's map at the end,
/// for the stability judge.
pub fn write(
    out: &Path,
    site: &SiteConfig,
    design: &Design,
    journal_path: &Path,
    mission: &MissionReport,
    times: RunTimes,
    ground: Option<PointCloud>,
) -> Result<DemoReport> {
    let journal = Journal::open(journal_path)?;
    let models = journal.models()?;
    let mut stones = Vec::new();
    let mut built = Vec::new();
    let mut unrefined = Vec::new();
    for placement in journal.standing()? {
        let id = &placement.placed.stone_id;
        let model = models
            .iter()
            .find(|m| &m.stone_id == id)
            .with_context(|| format!("the journal's as-built names {id}, which its inventory does not hold"))?;
        let mesh = Mesh::from_wire(&model.mesh).with_context(|| format!("the model of {id} in the journal"))?;
        let world_from_stone = isometry_from_pose("placed pose", &placement.placed.world_from_stone)
            .with_context(|| format!("the placed pose of {id} in the journal"))?;
        stones.push(AsBuiltStone {
            stone_id: id.clone(),
            mesh,
            world_from_stone,
        });
        if !placement.placed.refined {
            unrefined.push(id.clone());
            continue;
        }
        built.push(BuiltStone {
            model: model.clone(),
            world_from_stone: placement.placed.world_from_stone,
        });
    }
    let mut not_measured = Vec::new();
    let stability = match (ground, built.is_empty()) {
        (Some(map), false) => {
            let request = PlanNextRequest {
                design: design.clone(),
                ground: Ground {
                    map: Some(map),
                    elevation: None,
                },
                as_built: built,
                candidates: Vec::new(),
                seed: 0,
                alternatives: 0,
                turned_over: false,
            };
            match stability::judge(&request, &site.wall_planner) {
                Ok(judged) => Some(StabilityFigures {
                    unrefined,
                    ..StabilityFigures::new(judged, &site.wall_planner.stability)
                }),
                Err(e) => {
                    not_measured.push(format!("stability: the judge refused the as-built ({e})"));
                    None
                }
            }
        }
        (None, false) => {
            not_measured.push("stability: no map from mapping at the end to judge the wall on".into());
            None
        }
        (_, true) => {
            if !stones.is_empty() {
                // Unrefined poses are the plan's, not where the stones lie (see above).
                not_measured.push(format!(
                    "stability: none of the {} placed stones was refined ({})",
                    stones.len(),
                    unrefined.join(", ")
                ));
            }
            None
        }
    };
    let cycles = cycles(&journal)?;
    let mut files = Vec::new();
    let wall = match Wall::new(design) {
        Ok(wall) => {
            let measures = as_built::measure(&wall, &stones);
            files.extend(pictures(out, &wall, &stones, &measures)?);
            Some(WallFigures::from(&measures))
        }
        Err(_) => None,
    };
    for (name, text) in [
        ("as_built.obj", as_built::to_obj(&stones)),
        ("as_built.ply", as_built::to_ply(&stones)),
    ] {
        std::fs::write(out.join(name), text).with_context(|| format!("cannot write {}", out.join(name).display()))?;
        files.push(name.to_string());
    }
    if out.join("run.rrd").exists() {
        files.push("run.rrd".into());
    }
    let report = DemoReport {
        site: site.site_id().to_string(),
        stopped_code: mission.stopped.code.clone(),
        stopped_message: mission.stopped.message.clone(),
        stones_available: match &site.inventory {
            InventoryConfig::Simulated { count, .. } => Some(*count),
            InventoryConfig::SimulatedMeshes { folder, .. } => {
                cairn_geometry::mesh_io::mesh_files(&site.resolve(folder))
                    .ok()
                    .map(|files| files.len() as u32)
            }
            InventoryConfig::Meshes { .. } => None,
        },
        stones_scanned: mission.stones_scanned,
        stones_placed: mission.stones_placed,
        counts: mission.counts.clone(),
        journal_events: journal.event_counts()?.into_iter().collect(),
        cycle: summary(&cycles),
        stones: cycles,
        wall,
        stability,
        times,
        not_measured,
        files: {
            files.extend(["report.json".to_string(), "report.md".to_string()]);
            files
        },
    };
    let json = serde_json::to_string_pretty(&report).context("the report does not serialise")?;
    std::fs::write(out.join("report.json"), json)
        .with_context(|| format!("cannot write {}", out.join("report.json").display()))?;
    std::fs::write(out.join("report.md"), markdown(&report))
        .with_context(|| format!("cannot write {}", out.join("report.md").display()))?;
    Ok(report)
}

/// Every placement's cycle the journal holds, in order.
fn cycles(journal: &Journal) -> Result<Vec<StoneCycle>> {
    const PAGE: usize = 1000;
    let mut cycles = Vec::new();
    let mut after = 0;
    loop {
        let page = journal.events(after, PAGE)?;
        let Some(last) = page.last() else { break };
        after = last.id;
        cycles.extend(
            page.iter()
                .filter(|e| e.kind == CYCLE_EVENT)
                .filter_map(|e| cycle::from_detail(&e.detail)),
        );
        if page.len() < PAGE {
            break;
        }
    }
    Ok(cycles)
}

fn summary(cycles: &[StoneCycle]) -> Option<CycleSummary> {
    if cycles.is_empty() {
        return None;
    }
    let n = cycles.len() as f64;
    let column = |f: fn(&StoneCycle) -> f64| cycles.iter().map(f).collect::<Vec<f64>>();
    let (mut plan, mut grasp) = (column(|c| c.plan_ms), column(|c| c.grasp_ms));
    let shifts = column(|c| c.settled_shift_m);
    Some(CycleSummary {
        plan_ms_median: percentile(&mut plan, 0.5),
        plan_ms_p95: percentile(&mut plan, 0.95),
        grasp_ms_median: percentile(&mut grasp, 0.5),
        grasp_ms_p95: percentile(&mut grasp, 0.95),
        cycle_site_s_mean: cycles.iter().map(|c| c.cycle_site_s).sum::<f64>() / n,
        cycle_wall_s_mean: cycles.iter().map(|c| c.cycle_wall_s).sum::<f64>() / n,
        settled_shift_m_mean: shifts.iter().sum::<f64>() / n,
        settled_shift_m_max: shifts.iter().copied().fold(0.0, f64::max),
        refined_share: cycles.iter().filter(|c| c.refined).count() as f64 / n,
        pipelined: cycles.iter().filter(|c| c.pipelined).count(),
        cycle_site_s_mean_pipelined: mean_of(cycles, true, |c| c.cycle_site_s),
        cycle_wall_s_mean_pipelined: mean_of(cycles, true, |c| c.cycle_wall_s),
        cycle_site_s_mean_not_pipelined: mean_of(cycles, false, |c| c.cycle_site_s),
        cycle_wall_s_mean_not_pipelined: mean_of(cycles, false, |c| c.cycle_wall_s),
    })
}

/// The mean of `f` over the cycles whose `pipelined` is `pipelined`; NaN for none.
fn mean_of(cycles: &[StoneCycle], pipelined: bool, f: fn(&StoneCycle) -> f64) -> f64 {
    let values: Vec<f64> = cycles.iter().filter(|c| c.pipelined == pipelined).map(f).collect();
    values.iter().sum::<f64>() / values.len() as f64
}

/// A figure for people: NaN as a dash.
fn fig(value: f64, decimals: usize) -> String {
    if value.is_finite() {
        format!("{value:.decimals$}")
    } else {
        "–".into()
    }
}

/// `report.md`: the same report, for people.
pub fn markdown(r: &DemoReport) -> String {
    let mut md = String::new();
    let available = r.stones_available.map_or("?".to_string(), |n| n.to_string());
    let _ = writeln!(md, "# cairn demo on {}\n", r.site);
    let _ = writeln!(
        md,
        "**{} of {available} stones placed** ({} scanned). Stopped: `{}`: {}.\n",
        r.stones_placed, r.stones_scanned, r.stopped_code, r.stopped_message
    );
    let _ = writeln!(
        md,
        "Machine time {} s; wall clock {} s (services' start-up included).\n",
        fig(r.times.machine_s, 0),
        fig(r.times.wall_clock_s, 0)
    );
    if let Some(w) = &r.wall {
        let _ = writeln!(md, "## The wall, as the mission knows it (models at refined poses)\n");
        let _ = writeln!(md, "| figure | value |\n|---|---|");
        for (what, value) in [
            ("mean height, m", fig(w.mean_height_m, 3)),
            ("share of the length at design height", fig(w.share_at_height, 2)),
            (
                "face deviation from the design, mean, m",
                fig(w.face_deviation_mean_m, 3),
            ),
            ("face deviation from the design, p95, m", fig(w.face_deviation_p95_m, 3)),
            ("share of the faces with holes", fig(w.hole_share, 2)),
            ("void ratio", fig(w.void_ratio, 2)),
            ("share of upper stones on two", fig(w.on_two_share, 2)),
        ] {
            let _ = writeln!(md, "| {what} | {value} |");
        }
        md.push('\n');
    }
    if let Some(st) = &r.stability {
        let name = |s: &Option<String>| s.as_deref().map_or(String::new(), |s| format!(" ({s})"));
        let _ = writeln!(
            md,
            "## Does it stand\n\nJudged in physics on the models at their refined poses and mapping's \
             last map, every stone free: the largest move in a {} s settle was {} m{}; in pushes \
             of {} g along and across the wall, {} m{}. Fallen in the pushes (moved over {} m or \
             turned over {}°): {}.\n",
            fig(st.settle_s, 0),
            fig(st.settle_m, 3),
            name(&st.settle_worst),
            fig(st.shake_g, 2),
            fig(st.shake_m, 3),
            name(&st.shake_worst),
            fig(st.fallen_m, 2),
            fig(st.fallen_deg, 0),
            if st.fallen.is_empty() {
                "none".to_string()
            } else {
                st.fallen.join(", ")
            }
        );
        if !st.unrefined.is_empty() {
            let _ = writeln!(
                md,
                "Left out of the judge, not refined (their poses are the plan's, not where they lie): {}.\n",
                st.unrefined.join(", ")
            );
        }
    }
    if let Some(c) = &r.cycle {
        let _ = writeln!(md, "## Per stone\n");
        let _ = writeln!(
            md,
            "Plan {} ms median ({} p95); grasp and motion planning {} ms median ({} p95); \
             a cycle {} s of machine time, {} s of wall clock on average; settled {} m from the \
             plan on average ({} m at most); {} % of the poses refined.\n",
            fig(c.plan_ms_median, 0),
            fig(c.plan_ms_p95, 0),
            fig(c.grasp_ms_median, 0),
            fig(c.grasp_ms_p95, 0),
            fig(c.cycle_site_s_mean, 1),
            fig(c.cycle_wall_s_mean, 1),
            fig(c.settled_shift_m_mean, 3),
            fig(c.settled_shift_m_max, 3),
            fig(c.refined_share * 100.0, 0)
        );
        let _ = writeln!(
            md,
            "{} of {} stones planned ahead, while the stone before was carried (pipelining): \
             their cycle {} s of machine time, {} s of wall clock on average; the others' {} s and {} s.\n",
            c.pipelined,
            r.stones.len(),
            fig(c.cycle_site_s_mean_pipelined, 1),
            fig(c.cycle_wall_s_mean_pipelined, 1),
            fig(c.cycle_site_s_mean_not_pipelined, 1),
            fig(c.cycle_wall_s_mean_not_pipelined, 1)
        );
        let _ = writeln!(
            md,
            "| # | stone | plans | plan ms | grasp ms | cycle s (machine) | cycle s (wall) | settled m | turned ° | refined | ahead |\n|---|---|---|---|---|---|---|---|---|---|---|"
        );
        for (i, s) in r.stones.iter().enumerate() {
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                i + 1,
                s.stone_id,
                s.plans,
                fig(s.plan_ms, 0),
                fig(s.grasp_ms, 0),
                fig(s.cycle_site_s, 1),
                fig(s.cycle_wall_s, 1),
                fig(s.settled_shift_m, 3),
                fig(s.settled_turn_deg, 1),
                if s.refined { "yes" } else { "no" },
                if s.pipelined { "yes" } else { "no" }
            );
        }
        md.push('\n');
    }
    let _ = writeln!(md, "## Outcomes of this run\n\n| outcome | count |\n|---|---|");
    for (what, n) in &r.counts {
        let _ = writeln!(md, "| {what} | {n} |");
    }
    for (file, caption) in [
        ("front.png", "The wall from outside its right face"),
        ("top.png", "The wall from above"),
        (
            "faces.png",
            "Each face's offset from the design, seen from outside it (the left face on top; 5 cm cells): \
             green within 2 cm, towards blue where recessed and red where proud (full colour at 15 cm), \
             black holes, grey not yet built",
        ),
    ] {
        if r.files.iter().any(|f| f == file) {
            let _ = writeln!(md, "\n{caption}:\n\n![{caption}]({file})");
        }
    }
    let _ = writeln!(md, "\n## Not measured yet\n");
    for what in &r.not_measured {
        let _ = writeln!(md, "- {what}");
    }
    let _ = writeln!(md, "\n## Files\n");
    for file in &r.files {
        let _ = writeln!(md, "- `{file}`");
    }
    if r.files.iter().any(|f| f == "run.rrd") {
        let _ = writeln!(
            md,
            "\nOpen the recording with `pip install rerun-sdk==0.36.3`, then `rerun run.rrd`."
        );
    }
    md
}

/// Pixels of a picture of the wall, and of a face map's cell.
const PICTURE_WIDTH: u32 = 1200;
const FACE_CELL_PX: u32 = 8;

/// `front.png` (the wall from outside its right face), `top.png` (from above) and `faces.png`
/// (both faces' offsets from the design, each seen from outside it); their names.
fn pictures(out: &Path, wall: &Wall, stones: &[AsBuiltStone], measures: &WallMeasures) -> Result<Vec<String>> {
    let shapes: Vec<Shape> = stones
        .iter()
        .enumerate()
        .map(|(i, s)| Shape {
            mesh: &s.mesh,
            world_from_mesh: s.world_from_stone,
            colour: STONE_COLOURS[i % STONE_COLOURS.len()],
        })
        .collect();
    let rotation = wall.world_from_design.rotation;
    let front = OrthoView {
        towards_viewer: Unit::new_normalize(rotation * -Vector3::y()),
        up: Vector3::z(),
    };
    let top = OrthoView {
        towards_viewer: Vector3::z_axis(),
        up: rotation * Vector3::y(),
    };
    let outline = wall.edges();
    let mut names = Vec::new();
    for (name, view, height) in [
        ("front.png", front, PICTURE_WIDTH / 3),
        ("top.png", top, PICTURE_WIDTH / 3),
    ] {
        write_png(
            &out.join(name),
            &render(&shapes, &outline, &view, PICTURE_WIDTH, height),
        )?;
        names.push(name.to_string());
    }
    write_png(&out.join("faces.png"), &face_picture(&measures.face_maps))?;
    names.push("faces.png".into());
    Ok(names)
}

/// Muted, distinct colours for the stones, in placement order.
const STONE_COLOURS: [[u8; 3]; 8] = [
    [190, 160, 120],
    [140, 150, 170],
    [170, 120, 110],
    [130, 160, 120],
    [180, 170, 150],
    [150, 120, 160],
    [120, 150, 150],
    [200, 140, 90],
];

/// The faces' maps one above the other (the left face on top), each as seen from outside the
/// wall: within 2 cm of the design green, recessed towards blue, proud towards red (full at
/// 15 cm), holes black, not yet built light grey.
fn face_picture(maps: &[FaceMap]) -> Image {
    let columns = maps.iter().map(|m| m.columns).max().unwrap_or(0) as u32;
    let rows: u32 = maps.iter().map(|m| m.rows as u32 + 2).sum();
    let mut image = Image::filled(
        columns.max(1) * FACE_CELL_PX,
        rows.max(1) * FACE_CELL_PX,
        [255, 255, 255],
    );
    let mut top_row = 0;
    for map in maps {
        // Seen from outside, the left face runs the other way.
        let mirrored = map.face == Some(Face::Left);
        for row in 0..map.rows {
            for column in 0..map.columns {
                let colour = match map.at(column, row) {
                    FaceCell::Unbuilt => [225, 225, 225],
                    FaceCell::Hole => [0, 0, 0],
                    FaceCell::Offset(offset) => offset_colour(offset),
                };
                let x = if mirrored { map.columns - 1 - column } else { column } as u32;
                let y = top_row + (map.rows - 1 - row) as u32;
                for dy in 0..FACE_CELL_PX {
                    for dx in 0..FACE_CELL_PX {
                        image.set(x * FACE_CELL_PX + dx, (y + 1) * FACE_CELL_PX + dy, colour);
                    }
                }
            }
        }
        top_row += map.rows as u32 + 2;
    }
    image
}

fn offset_colour(offset_m: f64) -> [u8; 3] {
    let within = 0.02;
    if offset_m.abs() <= within {
        return [90, 180, 90];
    }
    let t = ((offset_m.abs() - within) / (0.15 - within)).clamp(0.0, 1.0);
    let towards = if offset_m > 0.0 {
        [40.0, 80.0, 220.0]
    } else {
        [220.0, 50.0, 40.0]
    };
    let from = [90.0, 180.0, 90.0];
    [0, 1, 2].map(|i| (from[i] + (towards[i] - from[i]) * t).round() as u8)
}

fn write_png(path: &Path, image: &Image) -> Result<()> {
    let file = std::fs::File::create(path).with_context(|| format!("cannot write {}", path.display()))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), image.width, image.height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder
        .write_header()
        .with_context(|| format!("cannot write {}", path.display()))?;
    writer
        .write_image_data(&image.rgb)
        .with_context(|| format!("cannot write {}", path.display()))?;
    writer
        .finish()
        .with_context(|| format!("cannot write {}", path.display()))
}
