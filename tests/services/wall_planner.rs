//! The wall planner as its own process, asked over zenoh: three boulders and flat ground get a
//! best placement and ranked alternatives inside the design; killed and started again, it
//! answers the same request with the same plan (it keeps nothing between requests); a bad
//! request is refused as `bad_request`, naming the field, and the service goes on.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use anyhow::Result;
use cairn_fabric::probe;
use cairn_protocol::ServiceName;
use cairn_protocol::keys::RpcMethod;
use cairn_protocol::messages::{ModelProvenance, PointCloud, RpcCode, StoneModel};
use cairn_protocol::wall_plan::{Ground, PlanNextReply, PlanNextRequest};
use cairn_site_config::StonePreset;
use cairn_wall_planner::design::straight_wall;

use crate::harness::{EVENT_TIMEOUT, START_TIMEOUT, TestSite, rpc};

/// Planning is CPU-bound and CI's 2 cores are shared: a bound, not an expectation.
const PLAN_TIMEOUT: Duration = Duration::from_secs(60);

/// Generated boulders' models, from their true meshes.
fn boulders(count: u32, seed: u64) -> Vec<StoneModel> {
    let rock = cairn_sim::stones::Rock {
        density: 2700.0,
        density_std_dev: 100.0,
    };
    cairn_sim::stones::generate(StonePreset::Boulders, count, seed, rock)
        .unwrap()
        .into_iter()
        .map(|shape| {
            let geometry = cairn_scanning::model::build(
                &shape.mesh,
                &cairn_scanning::model::RockDensity::exact(2700.0),
                &Default::default(),
            )
            .unwrap();
            cairn_scanning::wire::model_to_wire(
                &shape.id,
                &geometry,
                ModelProvenance::Imported {
                    file: "true mesh".into(),
                },
            )
        })
        .collect()
}

/// Flat ground at z = 0 around a wall at the origin, every 5 cm, as mapping's dense map.
fn flat_ground() -> Ground {
    let mut points = Vec::new();
    for i in -60..=60 {
        for j in -40..=40 {
            points.push([i as f32 * 0.05, j as f32 * 0.05, 0.0]);
        }
    }
    Ground {
        map: Some(PointCloud::from_points(&points)),
        elevation: None,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plan_next_places_a_stone_the_same_after_a_restart_and_refuses_bad_requests() -> Result<()> {
    let mut site = TestSite::new("wall-rpc", |_| {})?;
    site.start(&[ServiceName::WallPlanner]).await?;
    let session = site.session().await?;
    let key = site.keys.rpc(ServiceName::WallPlanner, RpcMethod::PlanNext);
    let request = PlanNextRequest {
        design: straight_wall(3.0, 1.0, 1.2, 0.8),
        ground: flat_ground(),
        as_built: Vec::new(),
        candidates: boulders(4, 11),
        seed: 3,
        alternatives: 5,
        turned_over: false,
    };
    let reply = rpc::<_, PlanNextReply>(&session, key.clone(), request.clone(), PLAN_TIMEOUT).await?;
    let reply = reply
        .map_err(|e| anyhow::anyhow!("refused: {} {}", e.code, e.message))?
        .body;
    let ids: Vec<&str> = request.candidates.iter().map(|m| m.stone_id.as_str()).collect();
    assert!(ids.contains(&reply.best.stone_id.as_str()), "{}", reply.best.stone_id);
    // On the first course of a 3 m × 1.2 m footprint: inside it, on the ground.
    let p = reply.best.world_from_stone.translation;
    assert!(
        p[0].abs() <= 1.5 && p[1].abs() <= 0.6 && (0.0..=1.0).contains(&p[2]),
        "{p:?}"
    );
    let totals: Vec<f64> = std::iter::once(&reply.best)
        .chain(&reply.alternatives)
        .map(|a| a.score.total)
        .collect();
    assert!(totals.windows(2).all(|w| w[0] <= w[1]), "ranked best first: {totals:?}");
    // Every stone is placed or says why not.
    for id in &ids {
        let placed = std::iter::once(&reply.best)
            .chain(&reply.alternatives)
            .any(|a| a.stone_id == *id);
        assert!(placed || reply.refused.iter().any(|r| r.stone_id == *id), "{id}");
    }

    // Killed and started again: the same request gets the same plan.
    site.service(ServiceName::WallPlanner)?.signal(libc::SIGKILL)?;
    site.service(ServiceName::WallPlanner)?.wait_exit(EVENT_TIMEOUT).await?;
    probe::wait_gone(&session, &site.keys, ServiceName::WallPlanner, EVENT_TIMEOUT).await?;
    site.spawn_service(ServiceName::WallPlanner)?;
    probe::wait_alive(&session, &site.keys, &[ServiceName::WallPlanner], START_TIMEOUT).await?;
    let again = rpc::<_, PlanNextReply>(&session, key.clone(), request.clone(), PLAN_TIMEOUT).await?;
    let again = again
        .map_err(|e| anyhow::anyhow!("refused: {} {}", e.code, e.message))?
        .body;
    assert_eq!(again.best, reply.best);
    assert_eq!(again.alternatives, reply.alternatives);

    // The same stone twice is refused, naming the field.
    let mut twice = request.clone();
    twice.candidates.push(twice.candidates[0].clone());
    let refused = rpc::<_, PlanNextReply>(&session, key.clone(), twice, PLAN_TIMEOUT).await?;
    let error = refused.expect_err("a stone listed twice");
    assert_eq!(error.code, RpcCode::BadRequest, "{}", error.message);
    assert!(error.message.contains("candidates[4].stone_id"), "{}", error.message);

    // No ground at all is refused too.
    let refused = rpc::<_, PlanNextReply>(
        &session,
        key.clone(),
        PlanNextRequest {
            ground: Ground::default(),
            ..request.clone()
        },
        PLAN_TIMEOUT,
    )
    .await?;
    let error = refused.expect_err("no ground");
    assert_eq!(error.code, RpcCode::BadRequest, "{}", error.message);
    assert!(error.message.contains("ground"), "{}", error.message);

    // And it goes on planning.
    let last = rpc::<_, PlanNextReply>(&session, key, request, PLAN_TIMEOUT).await?;
    assert!(last.is_ok_and(|r| r.body.best == reply.best));
    Ok(())
}
