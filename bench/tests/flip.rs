//! Stones whose place turns them over, flipped on the twin: tipped onto another face beside
//! where they lie, then regrasped and placed (`cairn_bench::pick_place::flip_on_twin`, the code
//! behind the `pick_place/flipped` figure).

use cairn_bench::pick_place::flip_on_twin;
use cairn_site_config::SiteConfig;

#[test]
fn a_stone_that_cannot_be_placed_as_it_lies_is_flipped_and_placed() {
    let site = SiteConfig::embedded_default().unwrap();
    let (attempts, collisions) = flip_on_twin(&site, 5).unwrap();
    for a in &attempts {
        eprintln!(
            "{}: {} (tilt {:.0}°, {} tried in {:.1} s) tip rest {:?} place rest {:?} {}",
            a.stone_id,
            a.outcome,
            a.tilt_deg,
            a.tried,
            a.plan_flip_s,
            a.tip_rest_error,
            a.place_rest_error,
            a.detail.chars().take(200).collect::<String>()
        );
    }
    eprintln!("collisions {collisions:?}");
    assert_eq!(attempts.len(), 5);
    // Held to what it does today (2026-12-18: 1 of the 5 stones nearest the machine; the
    // others, deep in the stock, have no face the jaws can tip them onto there), so that a
    // regression fails.
    let flipped: Vec<_> = attempts.iter().filter(|a| a.outcome == "flipped").collect();
    assert!(!flipped.is_empty(), "none of 5 flipped");
    // Every flip not made says why.
    assert!(
        attempts
            .iter()
            .all(|a| !a.outcome.is_empty() && (a.outcome == "flipped" || !a.detail.is_empty()))
    );
    for a in &flipped {
        // Turned over where it was to go: within 10 cm and 10° of its place.
        let (metres, degrees) = a.place_rest_error.unwrap();
        assert!(
            metres <= 0.1 && degrees <= 10.0,
            "{}: {metres:.3} m, {degrees:.1}°",
            a.stone_id
        );
    }
    // The machine walks with the jaws and the stone raised over the stones it passes.
    assert!(collisions.iter().all(|c| c.phase != "walk"), "{collisions:?}");
}
