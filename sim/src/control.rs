//! Control and judge endpoint: loopback HTTP/JSON.
//!
//! | route | body | answer |
//! |---|---|---|
//! | `GET /` | | route list (text) |
//! | `GET /ports` | | bound addresses of every device ([`crate::ports::Ports`]) |
//! | `POST /episode/start` | `{"seed":u64,"material":"seen"\|"unseen","ranges":{"x_mm":[a,b],"y_mm":[a,b],"yaw_deg":[a,b],"height_mm":[a,b]}}` (all optional) | `{"episode_id":n,"spec":{..},"pose":{x,y,yaw,height}}` |
//! | `POST /episode/stop` | | the final outcome (frozen) |
//! | `GET /state` | | ground truth ([`crate::world::GroundTruth`]) |
//! | `GET /outcome` | | the paper's three conditions ([`crate::world::Outcome`]) + `ended` |
//! | `GET /faults` | | current faults per device |
//! | `POST /faults` | `{"device":"ati"\|"psm1"\|"psm2"\|"psm1_teleop"\|"psm2_teleop"\|"camera", <FaultConfig fields>}` | the device's new faults |
//! | `GET /stats` | | device counters (malformed requests etc.) |

use std::net::{TcpListener, TcpStream};
use std::sync::Arc;
use std::thread::JoinHandle;

use serde_json::{json, Value};

use crate::faults::FaultConfig;
use crate::http::{self, Request};
use crate::ports::Ports;
use crate::shared::Shared;
use crate::world::EpisodeSpec;
use schemas::sim_api::{EpisodeStart, OutcomeReply};

pub(crate) fn spawn(shared: Arc<Shared>, listener: TcpListener, ports: Ports) -> JoinHandle<()> {
    let sh = shared.clone();
    let handler: http::Handler =
        Arc::new(move |req: Request, mut s: TcpStream| handle(&sh, &ports, req, &mut s));
    http::serve(
        "control",
        listener,
        shared.shutdown.clone(),
        shared.stats.http_malformed.clone(),
        handler,
    )
}

fn bad(shared: &Shared, s: &mut TcpStream, msg: String) {
    shared
        .stats
        .http_malformed
        .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    http::respond_json(s, 400, &json!({ "error": msg }));
}

fn handle(shared: &Shared, ports: &Ports, req: Request, s: &mut TcpStream) {
    match (req.method.as_str(), req.path.as_str()) {
        ("GET", "/") => http::respond(s, 200, "text/plain", ROUTES.as_bytes()),
        ("GET", "/ports") => http::respond_json(s, 200, ports),
        ("GET", "/state") => {
            let gt = shared.slot().world.ground_truth();
            http::respond_json(s, 200, &gt)
        }
        ("GET", "/outcome") => get_outcome(shared, s),
        ("GET", "/stats") => http::respond_json(s, 200, &shared.stats.snapshot()),
        ("GET", "/faults") => http::respond_json(s, 200, &shared.faults.all()),
        ("POST", "/episode/start") => start_episode(shared, &req, s),
        ("POST", "/episode/stop") => {
            let mut slot = shared.slot();
            if slot.final_outcome.is_none() {
                slot.final_outcome = Some(slot.world.outcome());
            }
            let o = slot.final_outcome.clone();
            drop(slot);
            http::respond_json(s, 200, &o)
        }
        ("POST", "/faults") => set_faults(shared, &req, s),
        ("GET", _) | ("POST", _) => http::respond(s, 404, "text/plain", ROUTES.as_bytes()),
        _ => http::respond(s, 405, "text/plain", b"GET or POST\n"),
    }
}

/// `GET /outcome`: the frozen outcome once stopped, else the verdict so far.
fn get_outcome(shared: &Shared, s: &mut TcpStream) {
    let slot = shared.slot();
    let (outcome, ended) = match &slot.final_outcome {
        Some(o) => (o.clone(), true),
        None => (slot.world.outcome(), false),
    };
    let reply = OutcomeReply {
        outcome,
        ended,
        episode_id: slot.episode_id,
    };
    http::respond_json(s, 200, &reply)
}

/// `POST /episode/start`: the body's fields over the scenario's episode.
fn start_episode(shared: &Shared, req: &Request, s: &mut TcpStream) {
    let body: EpisodeStart = if req.body.iter().all(u8::is_ascii_whitespace) {
        EpisodeStart::default()
    } else {
        match serde_json::from_slice(&req.body) {
            Ok(b) => b,
            Err(e) => return bad(shared, s, format!("bad body: {e}")),
        }
    };
    let base = &shared.scenario.episode;
    let spec = EpisodeSpec {
        seed: body.seed.unwrap_or(base.seed),
        material: body.material.unwrap_or(base.material),
        ranges: body.ranges.unwrap_or_else(|| base.ranges.clone()),
    };
    let id = shared.start_episode(&spec);
    let pose = shared.slot().world.pose();
    tracing::info!(id, seed = spec.seed, material = ?spec.material, "episode started");
    http::respond_json(
        s,
        200,
        &json!({"episode_id": id, "spec": spec, "pose": pose}),
    )
}

/// `POST /faults`: `{"device": name, ...FaultConfig}`.
fn set_faults(shared: &Shared, req: &Request, s: &mut TcpStream) {
    let mut v: Value = match serde_json::from_slice(&req.body) {
        Ok(v) => v,
        Err(e) => return bad(shared, s, format!("bad body: {e}")),
    };
    let Some(obj) = v.as_object_mut() else {
        return bad(shared, s, "body must be an object".into());
    };
    let Some(dev) = obj
        .remove("device")
        .and_then(|d| d.as_str().map(str::to_owned))
    else {
        return bad(shared, s, "missing \"device\"".into());
    };
    let cfg: FaultConfig = match serde_json::from_value(Value::Object(obj.clone())) {
        Ok(c) => c,
        Err(e) => return bad(shared, s, format!("bad faults: {e}")),
    };
    if !shared.faults.set(&dev, cfg.clone()) {
        return bad(shared, s, format!("unknown device {dev:?}"));
    }
    tracing::info!(device = %dev, faults = ?cfg, "faults set");
    http::respond_json(s, 200, &json!({"device": dev, "faults": cfg}))
}

const ROUTES: &str = "forceact sim control\n\
GET  /ports            bound addresses\n\
POST /episode/start    {\"seed\":1,\"material\":\"seen\"|\"unseen\",\"ranges\":{...}}\n\
POST /episode/stop     freeze and return the outcome\n\
GET  /state            ground truth\n\
GET  /outcome          the paper's three conditions\n\
GET  /faults           faults per device\n\
POST /faults           {\"device\":\"ati\",\"loss\":0.1,...}\n\
GET  /stats            counters\n";
