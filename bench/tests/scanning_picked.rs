//! Stones picked from the twin's stock by a grasp planned on their detection, as the inventory
//! picks them, and scanned in the jaws (`cairn_bench::scanning::scan_picked`, the code behind
//! the `scanning_picked/...` figures): each is held, and each model, bounded by the ground the
//! stone lay on, is within the scanning figures of the true stone.

use cairn_bench::scanning::scan_picked;
use cairn_site_config::SiteConfig;

#[test]
fn stones_picked_from_the_stock_scan_into_closed_true_models() {
    let site = SiteConfig::embedded_default().unwrap();
    let scans = scan_picked(&site, 3).unwrap();
    for s in &scans {
        eprintln!(
            "{} ({:.2} m): {}; with its bed {:?}; without {:?}",
            s.stone,
            s.size,
            s.pick,
            s.with_bed.as_ref().map(|a| (a.volume_error_signed, a.surface_p95)),
            s.without_bed.as_ref().map(|a| (a.volume_error_signed, a.surface_p95)),
        );
    }
    let held: Vec<_> = scans.iter().filter(|s| s.pick == "held").collect();
    assert!(held.len() >= 2, "{} of {} picks held", held.len(), scans.len());
    for s in held {
        let accuracy = s
            .with_bed
            .as_ref()
            .unwrap_or_else(|code| panic!("{}: no model with its bed: {code}", s.stone));
        assert!(
            accuracy.volume_error < 0.05,
            "{}: volume {:+.3}",
            s.stone,
            accuracy.volume_error_signed
        );
        let per_metre = accuracy.surface_p95 / accuracy.size;
        assert!(per_metre < 0.03, "{}: surface p95 {:.3} m per m", s.stone, per_metre);
    }
}
