use std::path::Path;

use cairn_protocol::ServiceName;

use crate::{DesignConfig, LOCALHOST_TOML, SiteConfig, SiteError};

fn with(edit: impl FnOnce(&str) -> String) -> Result<SiteConfig, SiteError> {
    SiteConfig::from_toml_str(&edit(LOCALHOST_TOML), "edited.toml", Path::new("."))
}

fn problems(result: Result<SiteConfig, SiteError>) -> Vec<String> {
    match result {
        Err(e @ SiteError::Invalid { .. }) => e.problems().iter().map(|p| p.to_string()).collect(),
        Err(other) => vec![other.to_string()],
        Ok(_) => Vec::new(),
    }
}

#[test]
fn the_shipped_sites_are_valid() {
    let local = SiteConfig::embedded_default().unwrap();
    assert_eq!(local.site_id().as_str(), "localhost");
    assert_eq!(local.placements().len(), ServiceName::ALL.len());
    let field = SiteConfig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("sites/field.toml")).unwrap();
    assert_eq!(field.machines.len(), 3);
    // Every service has exactly one home in the field layout.
    for s in ServiceName::ALL {
        assert!(field.machine_of(s).is_some(), "{s} has no machine");
    }
}

#[test]
fn the_example_inventories_fit_their_stock_areas() {
    for (file, count) in [("boulders-40.toml", 40), ("hand-sized-160.toml", 160)] {
        let site = SiteConfig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("sites").join(file)).unwrap();
        match site.inventory {
            crate::InventoryConfig::Simulated { count: c, .. } => assert_eq!(c, count, "{file}"),
            other => panic!("{file} is not generated: {other:?}"),
        }
    }
}

#[test]
fn a_stock_area_too_small_for_the_inventory_is_refused_with_the_numbers() {
    let msg = problems(with(|t| t.replace("count = 24", "count = 60")));
    assert_eq!(msg.len(), 1, "{msg:?}");
    assert!(
        msg[0].starts_with("sim.stock_area_radius: 60 Boulders stones")
            && msg[0].contains("need a stock area of radius ≥")
            && msg[0].contains("it is 6 m"),
        "{msg:?}"
    );
    // The same count fits a wider area.
    let wide = with(|t| {
        t.replace("count = 24", "count = 60")
            .replace("stock_area_centre = [8.0, 0.0]", "stock_area_centre = [9.0, 0.0]")
            .replace("stock_area_radius = 6.0", "stock_area_radius = 10.0")
    });
    assert!(wide.is_ok(), "{:?}", problems(wide));
}

#[test]
fn clients_dial_their_router_on_loopback() {
    let field = SiteConfig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("sites/field.toml")).unwrap();
    let excavator = field.machine_of(ServiceName::Sim).unwrap();
    assert_eq!(field.local_router_endpoint(&excavator).unwrap(), "tcp/127.0.0.1:7447");
}

#[test]
fn an_unknown_service_is_named_with_its_line() {
    let msg = problems(with(|t| t.replace("\"viewer\"]", "\"viewer\", \"planner\"]")));
    assert_eq!(msg.len(), 1);
    assert!(
        msg[0].contains("edited.toml") && msg[0].contains("unknown service \"planner\""),
        "{msg:?}"
    );
    assert!(msg[0].contains("line"), "{msg:?}");
}

#[test]
fn a_negative_height_names_the_field() {
    let msg = problems(with(|t| t.replace("height = 1.2", "height = -1.2")));
    assert!(
        msg.iter()
            .any(|m| m.starts_with("design.height: must be a positive number")),
        "{msg:?}"
    );
}

#[test]
fn nan_is_not_a_number_we_accept() {
    let msg = problems(with(|t| t.replace("friction = 0.7", "friction = nan")));
    assert!(msg.iter().any(|m| m.starts_with("sim.friction")), "{msg:?}");
}

#[test]
fn a_port_clash_on_one_host_is_found() {
    let msg = problems(with(|t| {
        format!("{t}\n[machines.other]\nrole = \"laptop\"\nlisten = [\"tcp/127.0.0.1:7447\"]\n").replace(
            "[design]",
            "[machines.zz]\nrole = \"cloud\"\nlisten = [\"tcp/127.0.0.1:7448\", \"tcp/127.0.0.1:7448\"]\n\n[design]",
        )
    }));
    assert!(
        msg.iter()
            .any(|m| m.starts_with("machines.other.listen[0]") && m.contains("clashes with machine local")),
        "{msg:?}"
    );
    assert!(
        msg.iter()
            .any(|m| m.starts_with("machines.zz.listen[1]") && m.contains("already used")),
        "{msg:?}"
    );
}

#[test]
fn a_service_on_two_machines_is_refused() {
    let msg = problems(with(|t| {
        t.replace("[design]", "[machines.second]\nrole = \"cloud\"\nlisten = [\"tcp/127.0.0.1:7450\"]\nservices = [\"mapping\"]\n\n[design]")
    }));
    assert!(
        msg.iter().any(|m| m.contains("(mapping)") && m.contains("exactly one")),
        "{msg:?}"
    );
}

#[test]
fn a_missing_mesh_file_is_named() {
    let msg = problems(with(|t| {
        let start = t.find("[design]").unwrap();
        let end = t.find("[inventory]").unwrap();
        format!(
            "{}[design]\nkind = \"mesh\"\npath = \"designs/nowhere.obj\"\n\n{}",
            &t[..start],
            &t[end..]
        )
    }));
    assert!(
        msg.iter().any(|m| m.starts_with("design.path: mesh file")
            && m.contains("nowhere.obj")
            && m.contains("does not exist")),
        "{msg:?}"
    );
}

#[test]
fn an_existing_mesh_design_loads_relative_to_the_site_file() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("designs")).unwrap();
    std::fs::write(dir.path().join("designs/wall.obj"), "v 0 0 0\n").unwrap();
    let start = LOCALHOST_TOML.find("[design]").unwrap();
    let end = LOCALHOST_TOML.find("[inventory]").unwrap();
    let text = format!(
        "{}[design]\nkind = \"mesh\"\npath = \"designs/wall.obj\"\n\n{}",
        &LOCALHOST_TOML[..start],
        &LOCALHOST_TOML[end..]
    );
    let path = dir.path().join("site.toml");
    std::fs::write(&path, text).unwrap();
    let site = SiteConfig::load(&path).unwrap();
    assert!(matches!(site.design, DesignConfig::Mesh { .. }));
}

#[test]
fn bad_endpoints_say_what_is_expected() {
    let msg = problems(with(|t| t.replace("tcp/127.0.0.1:7447", "udp/127.0.0.1:99999")));
    assert!(
        msg.iter()
            .any(|m| m.starts_with("machines.local.listen[0]") && m.contains("transport \"udp\"")),
        "{msg:?}"
    );
    let msg = problems(with(|t| t.replace("tcp/127.0.0.1:7447", "tcp/127.0.0.1:99999")));
    assert!(msg.iter().any(|m| m.contains("port \"99999\"")), "{msg:?}");
}

#[test]
fn an_unknown_field_is_an_error_not_ignored() {
    let msg = problems(with(|t| t.replace("friction = 0.7", "friction = 0.7\nfrictoin = 0.8")));
    assert!(msg[0].contains("frictoin"), "{msg:?}");
}

#[test]
fn a_bad_site_id_is_refused() {
    let msg = problems(with(|t| t.replace("id = \"localhost\"", "id = \"local/host\"")));
    assert!(msg[0].contains("'/'"), "{msg:?}");
}

#[test]
fn joint_limits_are_checked() {
    let msg = problems(with(|t| {
        t.replace("name = \"stick\"\nmin = -2.6", "name = \"stick\"\nmin = 0.5")
    }));
    assert!(
        msg.iter()
            .any(|m| m.starts_with("limits.joints[2].max") && m.contains("must exceed min")),
        "{msg:?}"
    );
    let msg = problems(with(|t| t.replace("name = \"gripper\"", "name = \"grabber\"")));
    assert!(msg.iter().any(|m| m.contains("unknown joint \"grabber\"")), "{msg:?}");
    assert!(
        msg.iter().any(|m| m.contains("joint \"gripper\" has no limits")),
        "{msg:?}"
    );
}

#[test]
fn an_inconsistent_batter_is_refused() {
    let msg = problems(with(|t| {
        t.replace("top_width = 0.7", "top_width = 0.7\nbatter_deg = 30.0")
    }));
    assert!(
        msg.iter()
            .any(|m| m.starts_with("design.batter_deg") && m.contains("11.77")),
        "{msg:?}"
    );
    assert!(
        problems(with(
            |t| t.replace("top_width = 0.7", "top_width = 0.7\nbatter_deg = 11.8")
        ))
        .is_empty()
    );
}

#[test]
fn a_site_survives_a_trip_through_toml() {
    let site = SiteConfig::embedded_default().unwrap();
    let again = SiteConfig::from_toml_str(&site.to_toml().unwrap(), "again", Path::new(".")).unwrap();
    assert_eq!(site, again);
}

#[test]
fn all_problems_are_reported_at_once() {
    let msg = problems(with(|t| {
        t.replace("height = 1.2", "height = 0")
            .replace("count = 24", "count = 0")
    }));
    assert!(msg.len() >= 2, "{msg:?}");
}

#[test]
fn the_first_spelling_of_stock_area_centre_still_reads() {
    let old = with(|t| t.replace("stock_area_centre", "stock_area_center")).unwrap();
    let new = SiteConfig::embedded_default().unwrap();
    assert_eq!(old.sim.stock_area_centre, new.sim.stock_area_centre);
}

#[test]
fn a_grip_that_cannot_hold_the_payload_names_the_field() {
    let msg = problems(with(|t| {
        t.replace("max_grip_force = 80000.0", "max_grip_force = 1000.0")
    }));
    assert!(
        msg.iter()
            .any(|m| m.starts_with("limits.max_grip_force: 1000 N cannot hold max_payload")),
        "{msg:?}"
    );
}

#[test]
fn lockstep_bounds_name_their_field_and_the_table_may_be_left_out() {
    let msg = problems(with(|t| {
        t.replace("lag_s = 0.2", "lag_s = -1.0")
            .replace("timeout_s = 2.0", "timeout_s = 0.0")
    }));
    assert!(msg.iter().any(|m| m.starts_with("sim.lockstep.lag_s:")), "{msg:?}");
    assert!(msg.iter().any(|m| m.starts_with("sim.lockstep.timeout_s:")), "{msg:?}");
    let without = with(|t| t.replace("[sim.lockstep]\nlag_s = 0.2\ntimeout_s = 2.0\n", "")).unwrap();
    assert_eq!(without.sim.lockstep, crate::params::LockstepParams::default());
}
