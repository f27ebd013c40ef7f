//! Stones picked from the twin's stock by the machine, laid down in a yard, and placed on a
//! wall, in the twin's own physics, from the planners' plans (`cairn_bench::pick_place`, the
//! code behind the `pick_place/...` figures): the grasps hold, and the stones come to rest
//! where they were planned.

use cairn_bench::pick_place::{beside_the_machine, build_on_twin};
use cairn_site_config::SiteConfig;

#[test]
fn planned_picks_and_placements_run_on_the_twin() {
    let site = SiteConfig::embedded_default().unwrap();
    let outcome = build_on_twin(&beside_the_machine(&site, 4, 4, 5).unwrap()).unwrap();
    for a in &outcome.attempts {
        eprintln!(
            "{} {}: {} {} | release {:?} settle {:?} rest {:?} | plan {:.2}+{:.2}+{:.2} s, machine {:.1} s",
            a.kind,
            a.stone_id,
            a.outcome,
            a.detail.chars().take(160).collect::<String>(),
            a.release_error,
            a.settle,
            a.rest_error,
            a.plan_next_s,
            a.grasp_s,
            a.motion_s,
            a.machine_s
        );
    }
    eprintln!(
        "yard: {}; wall: {}; collisions {:?}; final settle {:.4} m; {:.1} s",
        outcome.yard_stopped, outcome.stopped, outcome.collisions, outcome.final_settle, outcome.wall_s
    );
    // Held to what it does today (2026-12-17: 4 stones to the yard; on the wall at most one,
    // the others needing a flip or missing their grasp), so that a regression fails.
    assert!(
        outcome.in_yard() >= 3,
        "only {} stones reached the yard",
        outcome.in_yard()
    );
    for a in outcome.of("yard") {
        // A planned grasp holds: no motion that ran lost or missed its stone.
        if !a.outcome.starts_with("plan_") {
            assert_eq!(a.outcome, "placed", "{}: {} ({})", a.stone_id, a.outcome, a.detail);
        }
        // A stone laid down stays in its spot (the next is 2 m away), for perception to find.
        if let Some((metres, _)) = a.rest_error {
            assert!(metres <= 0.25, "{} rests {metres:.3} m from its yard spot", a.stone_id);
        }
    }
    // A stone on the wall rests within the 3 cm and 3° of its plan.
    for a in outcome.of("wall").filter(|a| a.outcome == "placed") {
        let (metres, degrees) = a.rest_error.unwrap();
        assert!(
            metres <= 0.03 && degrees <= 3.0,
            "{} rests {metres:.3} m, {degrees:.1}° from its plan",
            a.stone_id
        );
    }
    // Every placement not made says why.
    assert!(outcome.attempts.iter().all(|a| !a.outcome.is_empty()));
    // What stands, stays.
    assert!(
        outcome.final_settle < 0.01,
        "a placed stone moved {:.3} m",
        outcome.final_settle
    );
}
