//! The survey's detections as the inventory meets them: which can be picked to be scanned from
//! where the machine stands (`cairn_bench::grasp_planner::survey_picks`, the code behind the
//! `grasp_planner/survey_*` figures).
#![allow(clippy::unwrap_used)]

use cairn_bench::grasp_planner::survey_picks;
use cairn_site_config::SiteConfig;

#[test]
fn the_stones_at_the_edge_of_the_stock_can_be_picked_and_the_rest_say_why_not() {
    let site = SiteConfig::embedded_default().unwrap();
    let picks = survey_picks(&site, false).unwrap();
    eprintln!("{} of {} detections pickable", picks.pickable, picks.detections);
    for (code, (count, message)) in &picks.failures {
        eprintln!("{count} {code}: last {message}");
    }
    // Mapping finds the stock's stones (24 on the embedded site, some merged or split).
    assert!(picks.detections >= 18, "{} detections", picks.detections);
    // Held to what it does today (2026-12-18: 8 of 24; those deeper in the stock have no
    // clear station 4–6 m from them until the stones round them are gone; 18 with
    // `walk_round`, which is off by default), so that a regression fails.
    assert!(
        picks.pickable * 4 >= picks.detections,
        "{} of {} pickable",
        picks.pickable,
        picks.detections
    );
    // What is not pickable is refused for the site's reasons, never for the request's.
    assert!(
        picks.failures.keys().all(|code| !code.ends_with("bad_request")),
        "{:?}",
        picks.failures.keys().collect::<Vec<_>>()
    );
    assert_eq!(
        picks.pickable + picks.failures.values().map(|(n, _)| n).sum::<usize>(),
        picks.detections
    );
}
