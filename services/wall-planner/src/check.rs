//! `check_placement`: one placement planned earlier, dropped again in the planner's physics on
//! the as-built wall as it is now, by the same check `plan_next` makes of its candidates. A
//! sequencer that plans stone k+1 while stone k is carried (against k at its planned pose)
//! asks this once k is refined, and plans again only when the answer is no.
//!
//! Comparisons are written `!(x < limit)` on purpose: NaN fails them and is refused.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::time::Instant;

use cairn_geometry::convert::isometry_from_pose;
use cairn_protocol::wall_plan::{CheckPlacementReply, CheckPlacementRequest, PlanNextRequest, bounds};
use cairn_site_config::WallPlannerParams;

use crate::design::Wall;
use crate::input::{InputError, check_ground, decode};
use crate::physics;
use crate::plan::PlanError;
use crate::surface::{PlacedShape, TopSurface};

/// Whether `request`'s stone stands at its pose on its as-built wall (see the module's doc):
/// the as-built settled first in the planner's physics, as `plan_next` settles it, so that the
/// verdict measures what the stone moves, not the as-built's refinement error settling out.
pub fn check_placement(
    request: &CheckPlacementRequest,
    params: &WallPlannerParams,
) -> Result<CheckPlacementReply, PlanError> {
    let started = Instant::now();
    let wall = Wall::new(&request.design)?;
    let as_plan = PlanNextRequest {
        design: request.design.clone(),
        ground: request.ground.clone(),
        as_built: request.as_built.clone(),
        candidates: vec![request.stone.clone()],
        seed: 0,
        alternatives: 0,
        turned_over: false,
    };
    let (ground_world, elevation) = check_ground(&as_plan)?;
    let (placed, mut stones) = decode(&as_plan, &wall.world_from_design)?;
    let stone = stones.pop().ok_or_else(|| InputError {
        at: "stone".into(),
        message: "does not decode".into(),
    })?;
    let world_from_stone =
        isometry_from_pose("world_from_stone", &request.world_from_stone).map_err(|e| InputError {
            at: "world_from_stone".into(),
            message: e.to_string(),
        })?;
    if !(world_from_stone.translation.vector.norm() < bounds::MAX_COORDINATE) {
        return Err(InputError {
            at: "world_from_stone".into(),
            message: "beyond 100 km".into(),
        }
        .into());
    }
    let design_from_world = wall.world_from_design.inverse();
    let ground: Vec<_> = ground_world.iter().map(|p| design_from_world * p).collect();
    let shapes: Vec<Option<PlacedShape>> = placed.iter().map(PlacedShape::new).collect();
    let surface = TopSurface::build(&wall, &ground, elevation, &placed, &shapes, params.surface_cell);
    let ground_field = physics::ground_heightfield(&surface);
    let settled = physics::settle(params, &ground_field, &placed);
    let verdict = physics::check(
        params,
        &ground_field,
        &settled,
        &stone,
        &(design_from_world * world_from_stone),
    );
    Ok(CheckPlacementReply {
        stable: verdict.stable(params),
        candidate_displacement: verdict.candidate_displacement,
        placed_displacement: verdict.placed_displacement,
        at_rest: verdict.at_rest,
        check_s: started.elapsed().as_secs_f64(),
    })
}
