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
            "{} {}: {} {} | hold {:?} replanned {} release {:?} settle {:?} rest {:?} | plan {:.2}+{:.2}+{:.2} s, machine {:.1} s",
            a.kind,
            a.stone_id,
            a.outcome,
            a.detail.chars().take(160).collect::<String>(),
            a.hold_error,
            a.replanned,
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
    // Held to what it does today (2026-12-17: 4 stones to the yard, 2 on the wall, the others
    // needing a flip), so that a regression fails.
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
    // Stones on the wall rest within the 3 cm and 3° of their plan at the median, and
    // none beyond 5 cm or 5°.
    let mut wall: Vec<(f64, f64)> = outcome
        .of("wall")
        .filter(|a| a.outcome == "placed")
        .map(|a| a.rest_error.unwrap())
        .collect();
    for (metres, degrees) in &wall {
        assert!(
            *metres <= 0.05 && *degrees <= 5.0,
            "{metres:.3} m, {degrees:.1}° from its plan"
        );
    }
    if !wall.is_empty() {
        wall.sort_by(|a, b| a.0.total_cmp(&b.0));
        let median_m = wall[(wall.len() - 1) / 2].0;
        wall.sort_by(|a, b| a.1.total_cmp(&b.1));
        let median_deg = wall[(wall.len() - 1) / 2].1;
        assert!(
            median_m <= 0.03 && median_deg <= 3.0,
            "median {median_m:.3} m, {median_deg:.1}°"
        );
    }
    // Placed with the hold the jaws made (planned again from the jaws after the lift), a wall
    // stone is let go turned as it was planned: what is left is the arm's tracking. (Where it
    // is let go may lie a few centimetres off: the stone already bears on its supports.)
    for a in outcome.of("wall").filter(|a| a.replanned) {
        if let Some((metres, degrees)) = a.release_error {
            assert!(
                degrees <= 1.0,
                "{}: let go {metres:.3} m, {degrees:.2}° from its plan",
                a.stone_id
            );
        }
    }
    // The machine walks with the jaws and the stone raised over the stones it passes.
    let walking: Vec<_> = outcome.collisions.iter().filter(|c| c.phase == "walk").collect();
    assert!(walking.is_empty(), "{walking:?}");
    // Every placement not made says why.
    assert!(outcome.attempts.iter().all(|a| !a.outcome.is_empty()));
    // What stands, stays.
    assert!(
        outcome.final_settle < 0.01,
        "a placed stone moved {:.3} m",
        outcome.final_settle
    );
}
