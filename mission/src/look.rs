//! A look at a stone just let go. The two roof LiDARs spin about axes tilted 45° to either
//! side of the cabin's heading, so their bands cross the ground 4 to 7 m out between about 24°
//! and 44° off the arm's plane, and the arm's plane itself lies between them: a stone set down
//! where the arm reaches is not in the map however long the machine waits. The look turns the
//! cabin `turn` to one side so that a band crosses the stone, after raising the boom until
//! every moving link keeps `clearance` from every map point through the raise and the turn
//! (the arm swings sideways over the stock or the wall). Pure geometry: `plan_look` is tested
//! alone, the sequencer runs what it returns.

use cairn_geometry::kinematics::in_box;
use cairn_geometry::{Joints, MachineModel};
use cairn_protocol::grasp_plan::{MotionPhase, MotionStep};
use cairn_protocol::messages::{JointTrajectory, TrajectoryPoint};
use cairn_site_config::LimitsConfig;
use nalgebra::{Isometry3, Point3};

/// From the site file (`[mission.look]`): one definition, validated when it loads.
pub use cairn_site_config::mission::LookParams;

/// Links that stay where they are through a look (the chassis does not move), so the ground
/// under them is no obstacle to it.
const FIXED_LINKS: [&str; 5] = [
    "chassis",
    "leg_front_left",
    "leg_front_right",
    "leg_rear_left",
    "leg_rear_right",
];

/// The poses are checked at most this far apart in each joint, rad.
const CHECK_STEP: f64 = 0.02;

/// Through the raise, the links keep this clear of the stone just let go beside the jaws, m.
const LET_GO_CLEARANCE: f64 = 0.05;

/// Each trajectory uses this share of a joint's speed and acceleration limits.
const SPEED_SHARE: f64 = 0.7;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LookRefused {
    #[error(
        "no boom raise up to its limit ({boom_max:.2} rad) clears the swing either way by {clearance:.2} m{}",
        in_the_way.as_ref().map_or(String::new(), |w| format!("; in the way last: {w}"))
    )]
    Blocked {
        boom_max: f64,
        clearance: f64,
        /// The last check that failed, if any ran (none when neither turn is within the
        /// cabin's limits).
        in_the_way: Option<InTheWay>,
    },
    #[error("the site gives no limits for joint {0}")]
    NoLimits(&'static str),
}

/// A link of the arm and the point it came too near, in the raise or in the turn.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{link} near ({:.2}, {:.2}, {:.2}) in the {}", near[0], near[1], near[2], if *raising { "raise" } else { "turn" })]
pub struct InTheWay {
    pub link: &'static str,
    pub near: [f64; 3],
    pub raising: bool,
}

impl LookRefused {
    /// The stable code the sequencer counts by.
    pub fn code(&self) -> &'static str {
        match self {
            LookRefused::Blocked { .. } => "look_blocked",
            LookRefused::NoLimits(_) => "look_no_limits",
        }
    }
}

/// The look from `start` (the arm at rest), the chassis at `world_from_chassis`, among `map`'s
/// points and those of the stone just `let_go`: a boom raise (if one is needed) and a cabin
/// turn, the turn to whichever side needs the smaller raise (the left first). The joints'
/// limits are `limits`'.
pub fn plan_look(
    model: &MachineModel,
    limits: &LimitsConfig,
    params: &LookParams,
    world_from_chassis: &Isometry3<f64>,
    start: &Joints,
    map: &[Point3<f64>],
    let_go: &[Point3<f64>],
) -> Result<Vec<MotionStep>, LookRefused> {
    let boom = limits.joint("boom").ok_or(LookRefused::NoLimits("boom"))?;
    let cabin = limits.joint("cabin_yaw").ok_or(LookRefused::NoLimits("cabin_yaw"))?;
    // Only map points the arm could come near: within its reach round the cabin's axis.
    let poses = model.forward(world_from_chassis, start);
    let axis = poses.world_from_cabin.translation.vector;
    let moving = |joints: &Joints| {
        let poses = model.forward(world_from_chassis, joints);
        model
            .link_boxes(&poses)
            .into_iter()
            .filter(|(name, _, _)| !FIXED_LINKS.contains(name))
            .collect::<Vec<_>>()
    };
    let reach = moving(start)
        .iter()
        .map(|(_, pose, half)| (pose.translation.vector - axis).xy().norm() + half.norm())
        .fold(0.0, f64::max)
        + params.clearance;
    let within_reach = |points: &[Point3<f64>]| -> Vec<Point3<f64>> {
        points
            .iter()
            .filter(|p| (p.coords - axis).xy().norm() <= reach)
            .copied()
            .collect()
    };
    let near = within_reach(map);
    let let_go = within_reach(let_go);
    // What lies under the links and within the clearance already (the stone just let go,
    // under the jaws) the raise lifts them away from; the turn must clear it too.
    let boxes = moving(start);
    let is_under = |p: &Point3<f64>| {
        boxes
            .iter()
            .any(|(_, pose, half)| p.z < pose.translation.z && in_box(p, pose, half, params.clearance))
    };
    let (under, others): (Vec<Point3<f64>>, Vec<Point3<f64>>) = near.iter().partition(|p| is_under(p));
    // The stone just let go lies beside the open jaws too, nearer than the clearance: the
    // raise only may not touch it (a boom raise swings the jaws a little towards it).
    let (let_go_under, let_go_beside): (Vec<Point3<f64>>, Vec<Point3<f64>>) = let_go.iter().partition(|p| is_under(p));
    // The last check that failed, for the refusal.
    let in_the_way = std::cell::Cell::new(None);
    let clear = |joints: &Joints, points: &[&[Point3<f64>]], raising: bool| {
        moving(joints).iter().all(|(name, pose, half)| {
            let touching = || {
                raising
                    .then(|| let_go_beside.iter().find(|p| in_box(p, pose, half, LET_GO_CLEARANCE)))
                    .flatten()
            };
            match points
                .iter()
                .flat_map(|set| set.iter())
                .find(|p| in_box(p, pose, half, params.clearance))
                .or_else(touching)
            {
                Some(p) => {
                    in_the_way.set(Some(InTheWay {
                        link: name,
                        near: p.coords.into(),
                        raising,
                    }));
                    false
                }
                None => true,
            }
        })
    };
    let path_clear = |from: f64, to: f64, at: &dyn Fn(f64) -> Joints, points: &[&[Point3<f64>]], raising: bool| {
        let steps = ((to - from).abs() / CHECK_STEP).ceil().max(1.0) as usize;
        (0..=steps).all(|k| clear(&at(from + (to - from) * k as f64 / steps as f64), points, raising))
    };
    let sides: Vec<f64> = [params.turn, -params.turn]
        .into_iter()
        .map(|turn| start.cabin_yaw + turn)
        .filter(|yaw| (cabin.min..=cabin.max).contains(yaw))
        .collect();
    let (mut raised, mut raise_clear) = (start.boom, true);
    while raise_clear && raised <= boom.max {
        let lifted = Joints { boom: raised, ..*start };
        for &yaw in &sides {
            let turned = |y: f64| Joints { cabin_yaw: y, ..lifted };
            if path_clear(
                start.cabin_yaw,
                yaw,
                &turned,
                &[&under, &others, &let_go_under, &let_go_beside],
                false,
            ) {
                return Ok(steps(limits, start, raised, yaw, params.speed));
            }
        }
        let next = (raised + params.raise_step).min(boom.max);
        if next <= raised {
            break;
        }
        let raise = |b: f64| Joints { boom: b, ..*start };
        raise_clear = path_clear(raised, next, &raise, &[&others], true);
        raised = next;
    }
    Err(LookRefused::Blocked {
        boom_max: boom.max,
        clearance: params.clearance,
        in_the_way: in_the_way.take(),
    })
}

/// The raise (if any) and the turn, each one linear segment from rest to rest.
fn steps(limits: &LimitsConfig, start: &Joints, boom: f64, yaw: f64, turn_speed: f64) -> Vec<MotionStep> {
    let mut steps = Vec::new();
    if boom > start.boom {
        steps.push(segment(limits, "boom", boom - start.boom, boom, f64::INFINITY));
    }
    steps.push(segment(
        limits,
        "cabin_yaw",
        (yaw - start.cabin_yaw).abs(),
        yaw,
        turn_speed,
    ));
    steps
}

/// One joint from rest to rest through `distance` to `to`: no faster than `speed` nor a share
/// of the joint's limits, and long enough that the start and the stop fit its acceleration.
fn segment(limits: &LimitsConfig, joint: &str, distance: f64, to: f64, speed: f64) -> MotionStep {
    let (max_speed, max_accel) = limits
        .joint(joint)
        .map_or((speed, f64::INFINITY), |l| (l.max_speed, l.max_accel));
    let speed = speed.min(SPEED_SHARE * max_speed).max(1e-3);
    let accel = (SPEED_SHARE * max_accel).max(1e-3);
    // A linear segment starts and stops at once: its speed must change within its length.
    let duration = (distance / speed).max((distance / accel).sqrt()).max(0.5);
    MotionStep::Arm {
        phase: MotionPhase::Retreat,
        trajectory: JointTrajectory {
            trajectory_id: 0,
            joint_names: vec![joint.to_string()],
            points: vec![TrajectoryPoint {
                time_from_start: duration,
                positions: vec![to],
                velocities: Vec::new(),
            }],
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cairn_site_config::SiteConfig;

    fn machine() -> (MachineModel, LimitsConfig) {
        let site = SiteConfig::embedded_default().unwrap();
        (MachineModel::new(site.machine.clone()), site.limits.clone())
    }

    /// The arm out over a stone let go 5.5 m ahead, the jaws 1 m above the ground.
    fn retreated(model: &MachineModel) -> Joints {
        let chassis = Isometry3::identity();
        model
            .reach_down(&chassis, &Point3::new(5.5, 0.3, 1.0), 0.0, 0.6)
            .unwrap()
    }

    /// Where the arm stands after `steps` from `start`.
    fn arm_of(steps: &[MotionStep], start: &Joints) -> Joints {
        let mut joints = start.to_array();
        for step in steps {
            let MotionStep::Arm { trajectory, .. } = step else {
                panic!("{step:?}")
            };
            let last = trajectory.points.last().unwrap();
            for (name, value) in trajectory.joint_names.iter().zip(&last.positions) {
                joints[Joints::index(name).unwrap()] = *value;
            }
        }
        Joints::from_array(joints)
    }

    #[test]
    fn over_open_ground_the_cabin_turns_without_a_raise() {
        let (model, limits) = machine();
        let start = retreated(&model);
        let ground: Vec<Point3<f64>> = (-80..80)
            .flat_map(|i| (-80..80).map(move |j| Point3::new(i as f64 * 0.1, j as f64 * 0.1, 0.0)))
            .collect();
        let params = LookParams::default();
        let steps = plan_look(&model, &limits, &params, &Isometry3::identity(), &start, &ground, &[]).unwrap();
        assert_eq!(steps.len(), 1, "{steps:?}");
        let end = arm_of(&steps, &start);
        assert!((end.cabin_yaw - start.cabin_yaw - params.turn).abs() < 1e-9);
        assert_eq!(end.boom, start.boom);
    }

    #[test]
    fn a_tall_stone_beside_the_arm_is_cleared_by_a_raise_or_the_other_side() {
        let (model, limits) = machine();
        let start = retreated(&model);
        let params = LookParams::default();
        // A 1.6 m block to the left of the jaws, where the left turn would swing them.
        let block: Vec<Point3<f64>> = (0..20)
            .flat_map(|i| (0..20).map(move |k| Point3::new(5.0 + i as f64 * 0.05, 1.6, k as f64 * 0.08)))
            .collect();
        let steps = plan_look(&model, &limits, &params, &Isometry3::identity(), &start, &block, &[]).unwrap();
        let end = arm_of(&steps, &start);
        assert!(
            end.cabin_yaw < start.cabin_yaw || end.boom > start.boom,
            "turned into the block: {end:?}"
        );
        // Walled in on both sides higher than any raise lifts the arm clear of: refused.
        let walls: Vec<Point3<f64>> = [-1.0, 1.6]
            .into_iter()
            .flat_map(|y| {
                (0..60).flat_map(move |i| (0..80).map(move |k| Point3::new(3.0 + i as f64 * 0.1, y, k as f64 * 0.1)))
            })
            .collect();
        let refused = plan_look(&model, &limits, &params, &Isometry3::identity(), &start, &walls, &[]);
        assert!(matches!(refused, Err(LookRefused::Blocked { .. })), "{refused:?}");
    }

    #[test]
    fn the_stone_just_let_go_under_the_jaws_is_risen_from_then_cleared() {
        let (model, limits) = machine();
        let start = retreated(&model);
        let params = LookParams::default();
        // A stone's top 0.2 m under the jaws' tips, round the tool point.
        let stone: Vec<Point3<f64>> = (-5..=5)
            .flat_map(|i| (-5..=5).map(move |j| Point3::new(5.5 + i as f64 * 0.06, 0.3 + j as f64 * 0.06, 0.8)))
            .collect();
        let steps = plan_look(&model, &limits, &params, &Isometry3::identity(), &start, &stone, &[]).unwrap();
        assert_eq!(steps.len(), 2, "the turn needs a raise first: {steps:?}");
        let end = arm_of(&steps, &start);
        assert!(end.boom > start.boom);
    }

    #[test]
    fn the_stone_just_let_go_beside_the_open_jaws_is_only_not_touched_by_the_raise() {
        let (model, limits) = machine();
        let start = retreated(&model);
        let params = LookParams::default();
        // A stone's flank 0.15 m beside a jaw plate, from the ground to above the plate.
        let poses = model.forward(&Isometry3::identity(), &start);
        let (_, jaw, half) = model
            .link_boxes(&poses)
            .into_iter()
            .find(|(name, _, _)| *name == "jaw_left")
            .unwrap();
        let side = jaw.rotation * nalgebra::Vector3::y() * (half.y + 0.15);
        let flank: Vec<Point3<f64>> = (-4..=4)
            .flat_map(|i| {
                (0..20).map(move |k| {
                    let along = jaw.rotation * nalgebra::Vector3::x() * (i as f64 * 0.05);
                    Point3::new(0.0, 0.0, k as f64 * 0.1) + (jaw.translation.vector + side + along).xy().push(0.0)
                })
            })
            .filter(|p| p.z <= jaw.translation.z + half.z + 0.1)
            .collect();
        let planned = plan_look(&model, &limits, &params, &Isometry3::identity(), &start, &[], &flank);
        let steps = planned.unwrap();
        let end = arm_of(&steps, &start);
        assert!(end.cabin_yaw != start.cabin_yaw);
        // Turned, every moving link keeps the full clearance from it.
        let poses = model.forward(&Isometry3::identity(), &end);
        for (name, pose, half) in model.link_boxes(&poses) {
            if !FIXED_LINKS.contains(&name) {
                assert!(
                    !flank.iter().any(|p| in_box(p, &pose, &half, params.clearance)),
                    "{name}"
                );
            }
        }
    }

    #[test]
    fn every_segment_fits_the_joints_speed_and_acceleration() {
        let (model, limits) = machine();
        let start = retreated(&model);
        // To the right a wall higher than the arm can rise; to the left a rail 1.5 m up,
        // which the jaws (1 m up) pass only raised.
        let wall = (0..40).flat_map(|i| (0..40).map(move |k| Point3::new(3.0 + i as f64 * 0.1, -2.0, k as f64 * 0.1)));
        let rail = (0..40).map(|i| Point3::new(3.0 + i as f64 * 0.1, 2.2, 1.5));
        let obstacles: Vec<Point3<f64>> = wall.chain(rail).collect();
        let steps = plan_look(
            &model,
            &limits,
            &LookParams::default(),
            &Isometry3::identity(),
            &start,
            &obstacles,
            &[],
        )
        .unwrap();
        assert_eq!(steps.len(), 2, "no raise: {steps:?}");
        let mut joints = start;
        for step in &steps {
            let MotionStep::Arm { trajectory, .. } = step else {
                panic!("{step:?}")
            };
            let name = trajectory.joint_names[0].as_str();
            let limit = limits.joint(name).unwrap();
            let point = &trajectory.points[0];
            let from = joints.to_array()[Joints::index(name).unwrap()];
            let speed = (point.positions[0] - from).abs() / point.time_from_start;
            assert!(speed <= limit.max_speed, "{name}: {speed} rad/s");
            assert!(
                speed <= limit.max_accel * point.time_from_start,
                "{name}: starts too hard"
            );
            joints = arm_of(std::slice::from_ref(step), &joints);
        }
    }
}
