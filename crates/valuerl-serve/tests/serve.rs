//! Integration tests of the policy server with a websocket client (tungstenite's): replies
//! equal the in-process models, bad requests get an error and leave the server serving,
//! the health check and the API key, 16 concurrent clients with their own state, and the
//! graceful shutdown.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic: a panic is a test failure

use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::sync::OnceLock;
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};
use valuerl_core::Observation;
use valuerl_data::{encode_episode, Dataset, DatasetWriter};
use valuerl_online::OnlinePolicy;
use valuerl_policy::{Policy, PolicyConfig, Quality, Variant};
use valuerl_serve::msgpack::{decode, encode, Dtype, Item, NdArray};
use valuerl_serve::{Engine, ServeConfig, ServeSpec, Server, Shutdown};
use valuerl_sim::{demonstration, OperatorMix, SimOptions, Task};
use valuerl_value::live::LiveEpisode;
use valuerl_value::ValueConfig;

struct Fixture {
    _tmp: tempfile::TempDir,
    policy: PathBuf,
    adapter: PathBuf,
    value: PathBuf,
    /// Observations of the first episode (every camera, dataset order).
    frames: Vec<Observation>,
    cameras: Vec<String>,
}

/// Four rendered chip demonstrations; a tiny BC policy (low-dimensional), a residual
/// adapter trained a few steps on it, and a tiny value estimator with a two-frame history
/// and state tokens, each trained a few steps. Built once for every test.
fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().to_path_buf();
        let opts = SimOptions::default();
        let spec = valuerl_sim::task::spec(Task::ChipInsertion, &opts);
        let mix: OperatorMix = "expert=0.5,novice=0.5".parse().unwrap();
        let mut w = DatasetWriter::create(&root.join("ds"), &spec, false).unwrap();
        for i in 0..4 {
            let ep = demonstration(Task::ChipInsertion, &opts, 3, i, &mix, None);
            w.append(&encode_episode(ep).unwrap()).unwrap();
        }
        let dataset = w.finish().unwrap().root;
        let mut pcfg = PolicyConfig::preset("tiny").unwrap();
        pcfg.variant = Variant::Bc;
        pcfg.train.steps = 4;
        pcfg.train.checkpoint_every = 4;
        let data = valuerl_policy::data::load(std::slice::from_ref(&dataset), &mut pcfg).unwrap();
        let policy = root.join("policy");
        valuerl_policy::train(&pcfg, &data, &policy, false, &mut |_| {
            valuerl_policy::Control::Continue
        })
        .unwrap();
        let adapter = root.join("adapter");
        let mut online = data.clone();
        for e in &mut online.episodes {
            e.quality = Some(vec![Quality::High; e.action.len()]);
        }
        let ad = valuerl_online::AdapterData::join(data, online).unwrap();
        let tr = valuerl_online::AdapterTrainConfig {
            steps: 3,
            batch_size: 4,
            checkpoint_every: 3,
            ..Default::default()
        };
        valuerl_online::train_adapter(
            &Policy::load(&policy).unwrap(),
            &ad,
            &valuerl_online::AdapterConfig::preset("tiny").unwrap(),
            &Default::default(),
            &tr,
            &adapter,
            false,
            None,
            &mut |_, _| valuerl_online::Control::Continue,
        )
        .unwrap();
        let mut vcfg = ValueConfig::preset("tiny").unwrap();
        vcfg.train.steps = 3;
        vcfg.train.batch_size = 2;
        vcfg.target.t_max = 600.0;
        vcfg.model.cameras = vec!["scene".into(), "closeup".into()];
        vcfg.model.history = valuerl_value::HistoryMode::Stack(2);
        vcfg.model.state_features = valuerl_value::config::SIM_STATE_FEATURES
            .iter()
            .map(|s| s.to_string())
            .collect();
        let ds = Dataset::open(&dataset).unwrap();
        valuerl_value::data::resolve_cameras(&mut vcfg, &ds).unwrap();
        let vdata = valuerl_value::data::load_dataset(&dataset, &vcfg).unwrap();
        let value = root.join("value");
        valuerl_value::train::train(&vcfg, &[vdata], &[1.0], &value, false, &mut |_| {
            valuerl_value::train::Control::Continue
        })
        .unwrap();
        let cameras = ds
            .info
            .image_keys()
            .iter()
            .map(|k| k.trim_start_matches("observation.images.").to_string())
            .collect();
        let ep = ds.episode(0, true).unwrap();
        let frames = ep
            .frames
            .iter()
            .map(|f| Observation {
                state: f.state.clone(),
                environment_state: f.environment_state.clone(),
                images: f.images.clone(),
            })
            .collect();
        Fixture {
            _tmp: tmp,
            policy,
            adapter,
            value,
            frames,
            cameras,
        }
    })
}

fn engine(adapter: bool, value: bool) -> Engine {
    let f = fixture();
    Engine::load(
        &f.policy,
        adapter.then_some(f.adapter.as_path()),
        value.then_some(f.value.as_path()),
        10.0,
        7,
    )
    .unwrap()
}

struct Running {
    addr: SocketAddr,
    stop: Shutdown,
    handle: std::thread::JoinHandle<()>,
    spec: ServeSpec,
}

fn start(engine: Engine, cfg: ServeConfig) -> Running {
    let server = Server::bind(
        engine,
        ServeConfig {
            port: 0,
            workers: 2,
            ..cfg
        },
    )
    .unwrap();
    let addr = server.local_addr().unwrap();
    let stop = server.shutdown_handle();
    let spec = server.spec().clone();
    let handle = std::thread::spawn(move || server.run().unwrap());
    Running {
        addr,
        stop,
        handle,
        spec,
    }
}

impl Running {
    fn stop(self) {
        self.stop.trigger();
        self.handle.join().unwrap();
    }
}

type Ws = WebSocket<MaybeTlsStream<TcpStream>>;

fn connect(addr: SocketAddr) -> (Ws, Item) {
    let (mut ws, _) = tungstenite::connect(format!("ws://{addr}")).unwrap();
    let meta = match ws.read().unwrap() {
        Message::Binary(b) => decode(&b).unwrap(),
        other => panic!("metadata frame expected, got {other:?}"),
    };
    (ws, meta)
}

/// The request for `obs` as a client builds it from the metadata's keys.
fn request(obs: &Observation, spec: &ServeSpec, cameras: &[String]) -> Item {
    let mut m = vec![(
        "observation.state".to_string(),
        Item::Array(NdArray::f32(vec![obs.state.len()], &obs.state)),
    )];
    if spec.env_dim.is_some() {
        m.push((
            "observation.environment_state".into(),
            Item::Array(NdArray::f32(
                vec![obs.environment_state.len()],
                &obs.environment_state,
            )),
        ));
    }
    for c in &spec.cameras {
        let i = cameras.iter().position(|x| x == c).unwrap();
        let img = &obs.images[i];
        m.push((
            format!("observation.images.{c}"),
            Item::Array(NdArray {
                dtype: Dtype::U8,
                shape: vec![img.height as usize, img.width as usize, 3],
                data: img.rgb.clone(),
            }),
        ));
    }
    Item::Map(m)
}

/// Sends `item`; `Ok(reply)` for a binary reply, `Err(text)` for an error frame.
fn infer(ws: &mut Ws, bytes: Vec<u8>) -> Result<Item, String> {
    ws.send(Message::binary(bytes)).unwrap();
    loop {
        match ws.read().unwrap() {
            Message::Binary(b) => return Ok(decode(&b).unwrap()),
            Message::Text(t) => return Err(t.to_string()),
            _ => {}
        }
    }
}

fn floats(item: Option<&Item>) -> (Vec<usize>, Vec<f32>) {
    match item {
        Some(Item::Array(a)) => (a.shape.clone(), a.to_f32().unwrap()),
        other => panic!("array expected, got {other:?}"),
    }
}

/// The observation as the server reads it from [`request`] (cameras in the served order).
fn served(obs: &Observation, spec: &ServeSpec, cameras: &[String]) -> Observation {
    match spec.parse(&request(obs, spec, cameras)).unwrap() {
        valuerl_serve::spec::Message::Infer(r) => r.obs,
        other => panic!("{other:?}"),
    }
}

/// The policy's view of a dataset observation (no cameras: the tiny policy is low-dimensional).
fn low_dim(obs: &Observation) -> Observation {
    Observation {
        state: obs.state.clone(),
        environment_state: obs.environment_state.clone(),
        images: Vec::new(),
    }
}

#[test]
fn replies_equal_the_in_process_policy_and_the_metadata_describes_them() {
    let f = fixture();
    let run = start(engine(false, false), ServeConfig::default());
    let (mut ws, meta) = connect(run.addr);
    let obs_meta = meta.get("observation").unwrap();
    assert!(obs_meta.get("observation.state").is_some());
    assert!(obs_meta.get("observation.environment_state").is_some());
    assert!(
        obs_meta.get("observation.images.scene").is_none(),
        "a low-dimensional policy reads no camera"
    );
    let pol = Policy::load(&f.policy).unwrap();
    let (h, d) = (pol.meta().config.model.horizon, pol.meta().dims.action);
    assert_eq!(
        meta.get("action").unwrap().get("shape"),
        Some(&Item::List(vec![Item::Int(h as i64), Item::Int(d as i64)]))
    );
    let mut local = pol.clone();
    let instruction = pol.meta().instructions[0].clone();
    let mut first = None;
    for (k, obs) in f.frames.iter().take(5).enumerate() {
        let reply = infer(&mut ws, encode(&request(obs, &run.spec, &f.cameras))).unwrap();
        local.reset(Engine::noise_seed(7, k as u64));
        let want = local
            .predict_action_chunk(&low_dim(obs), &instruction)
            .unwrap();
        let (shape, got) = floats(reply.get("actions"));
        assert_eq!(shape, vec![h, d]);
        assert_eq!(got, want.concat(), "request {k}");
        assert!(reply
            .get("server_timing")
            .unwrap()
            .get("infer_ms")
            .is_some());
        assert_eq!(
            reply
                .get("server_timing")
                .unwrap()
                .get("prev_total_ms")
                .is_some(),
            k > 0
        );
        if k == 0 {
            first = Some(got);
        }
    }
    // A reset restarts the request count: the first observation gets the first reply again.
    let reset = infer(&mut ws, encode(&Item::map([("reset", Item::Bool(true))]))).unwrap();
    assert_eq!(reset.get("reset"), Some(&Item::Bool(true)));
    let again = infer(
        &mut ws,
        encode(&request(&f.frames[0], &run.spec, &f.cameras)),
    )
    .unwrap();
    assert_eq!(Some(floats(again.get("actions")).1), first);
    drop(ws);
    run.stop();
}

#[test]
fn the_adapter_and_the_value_estimator_are_served_with_the_connections_history() {
    let f = fixture();
    let eng = engine(true, true);
    let run = start(eng.clone(), ServeConfig::default());
    assert_eq!(run.spec.cameras, vec!["scene", "closeup"]);
    let (mut ws, meta) = connect(run.addr);
    assert!(meta
        .get("observation")
        .unwrap()
        .get("observation.images.closeup")
        .is_some());
    let mut pol = OnlinePolicy::new(
        Policy::load(&f.policy).unwrap(),
        Some(valuerl_online::load_adapter(&f.adapter).unwrap()),
    );
    let v = eng.value.as_ref().unwrap();
    let mut live = LiveEpisode::new(&v.cfg);
    let instruction = pol.base.meta().instructions[0].clone();
    for (k, obs) in f.frames.iter().take(8).enumerate() {
        let reply = infer(&mut ws, encode(&request(obs, &run.spec, &f.cameras))).unwrap();
        pol.base.reset(Engine::noise_seed(7, k as u64));
        let (chunk, gate) = pol.chunk(&low_dim(obs), &instruction).unwrap();
        assert_eq!(
            floats(reply.get("actions")).1,
            chunk.concat(),
            "request {k}"
        );
        assert_eq!(floats(reply.get("gate")).1, gate, "request {k}");
        let served = served(obs, &run.spec, &f.cameras);
        live.push(eng.live_frame(&served, &run.spec).unwrap(), &v.cfg)
            .unwrap();
        let want = live.estimate(&v.model, &v.cfg, &instruction).unwrap();
        let Some(Item::Float(value)) = reply.get("value") else {
            panic!("no value in {reply:?}")
        };
        assert_eq!(*value, want.value, "request {k}");
        let (Some(Item::Float(frames)), Some(Item::Float(secs))) = (
            reply.get("remaining_time_frames"),
            reply.get("remaining_time_s"),
        ) else {
            panic!("no remaining time in {reply:?}")
        };
        assert_eq!(*frames, want.remaining_frames);
        assert!((secs - frames / 10.0).abs() < 1e-12);
    }
    drop(ws);
    run.stop();
}

#[test]
fn bad_requests_get_an_error_and_the_server_keeps_serving() {
    let f = fixture();
    let run = start(
        engine(false, false),
        ServeConfig {
            max_message_bytes: 64 * 1024,
            ..ServeConfig::default()
        },
    );
    let good = encode(&request(&f.frames[0], &run.spec, &f.cameras));
    let (mut ws, _) = connect(run.addr);
    let mut wrong_shape = request(&f.frames[0], &run.spec, &f.cameras);
    if let Item::Map(m) = &mut wrong_shape {
        m[0].1 = Item::Array(NdArray::f32(vec![2], &[0.0, 1.0]));
    }
    let mut unknown = request(&f.frames[0], &run.spec, &f.cameras);
    if let Item::Map(m) = &mut unknown {
        m.push(("observation.images.head".into(), Item::Nil));
    }
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (vec![0xa5, b'a'], "not msgpack"),
        (vec![0x93, 0x01], "not msgpack"),
        (vec![0xc0, 0xc0], "after the end"),
        (encode(&wrong_shape), "has shape [2]"),
        (encode(&unknown), "unknown key \"observation.images.head\""),
        (
            encode(&Item::Str("hi".into())),
            "a dict of observation features",
        ),
    ];
    for (bytes, want) in cases {
        let err = infer(&mut ws, bytes).unwrap_err();
        assert!(err.contains(want), "{err:?} should say {want:?}");
        assert!(
            infer(&mut ws, good.clone()).is_ok(),
            "served after {want:?}"
        );
    }
    ws.send(Message::text("{}")).unwrap();
    match ws.read().unwrap() {
        Message::Text(t) => assert!(t.contains("msgpack binary"), "{t}"),
        other => panic!("{other:?}"),
    }
    assert!(infer(&mut ws, good.clone()).is_ok());
    // Oversize: the error frame, then a close with code 1009.
    let (mut big, _) = connect(run.addr);
    big.send(Message::binary(vec![0u8; 100 * 1024])).unwrap();
    let mut texts = Vec::new();
    let mut code = None;
    loop {
        match big.read() {
            Ok(Message::Text(t)) => texts.push(t.to_string()),
            Ok(Message::Close(c)) => code = c.map(|c| u16::from(c.code)),
            Ok(_) => {}
            Err(_) => break,
        }
    }
    assert!(texts.iter().any(|t| t.contains("65536 bytes")), "{texts:?}");
    assert_eq!(code, Some(1009));
    drop(big);
    // The first connection and a new one are still served.
    assert!(infer(&mut ws, good.clone()).is_ok());
    let (mut other, _) = connect(run.addr);
    assert!(infer(&mut other, good).is_ok());
    // Plain HTTP: the health check, anything else refused.
    assert_eq!(
        http(run.addr, "GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n"),
        (200, "OK\n".into())
    );
    assert_eq!(http(run.addr, "GET / HTTP/1.1\r\nHost: x\r\n\r\n").0, 426);
    assert_eq!(
        http(run.addr, "POST /healthz HTTP/1.1\r\nHost: x\r\n\r\n").0,
        405
    );
    assert_eq!(http(run.addr, "garbage\r\n\r\n").0, 400);
    drop((ws, other));
    run.stop();
}

/// Sends a raw HTTP request; the status code and the body.
fn http(addr: SocketAddr, req: &str) -> (u16, String) {
    use std::io::{Read, Write};
    let mut s = TcpStream::connect(addr).unwrap();
    s.write_all(req.as_bytes()).unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    let code = out
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = out.split("\r\n\r\n").nth(1).unwrap_or("").to_string();
    (code, body)
}

#[test]
fn the_api_key_is_checked_and_other_addresses_need_one() {
    let f = fixture();
    let err = Server::bind(
        engine(false, false),
        ServeConfig {
            host: "0.0.0.0".parse().unwrap(),
            port: 0,
            ..ServeConfig::default()
        },
    )
    .err()
    .expect("refused");
    assert!(err.to_string().contains("--api-key"), "{err}");
    let run = start(
        engine(false, false),
        ServeConfig {
            api_key: Some("s3cret".into()),
            ..ServeConfig::default()
        },
    );
    match tungstenite::connect(format!("ws://{}", run.addr)) {
        Err(tungstenite::Error::Http(r)) => assert_eq!(r.status().as_u16(), 401),
        other => panic!("expected 401, got {:?}", other.map(|_| ())),
    }
    let mut req =
        tungstenite::client::IntoClientRequest::into_client_request(format!("ws://{}", run.addr))
            .unwrap();
    req.headers_mut()
        .insert("Authorization", "Api-Key wrong".parse().unwrap());
    assert!(tungstenite::connect(req.clone()).is_err());
    req.headers_mut()
        .insert("Authorization", "Api-Key s3cret".parse().unwrap());
    let (mut ws, _) = tungstenite::connect(req).unwrap();
    assert!(matches!(ws.read().unwrap(), Message::Binary(_)));
    let good = encode(&request(&f.frames[0], &run.spec, &f.cameras));
    assert!(infer(&mut ws, good).is_ok());
    drop(ws);
    run.stop();
}

/// 16 clients send the same sequence of 200 observations at different paces: with the
/// value estimator's per-connection history and the per-connection request count, every
/// client must get the same replies, and those of a single client checked in-process.
#[test]
fn sixteen_concurrent_clients_lose_no_reply_and_share_no_state() {
    let f = fixture();
    let eng = engine(false, true);
    let run = start(eng.clone(), ServeConfig::default());
    let n = 200;
    let reqs: Vec<Vec<u8>> = (0..n)
        .map(|k| encode(&request(&f.frames[k % 7], &run.spec, &f.cameras)))
        .collect();
    let reqs = std::sync::Arc::new(reqs);
    let clients: Vec<_> = (0..16)
        .map(|c| {
            let reqs = std::sync::Arc::clone(&reqs);
            let addr = run.addr;
            std::thread::spawn(move || {
                let (mut ws, _) = connect(addr);
                let mut out = Vec::with_capacity(reqs.len());
                for (k, r) in reqs.iter().enumerate() {
                    if (k + c) % 16 == 0 {
                        std::thread::sleep(std::time::Duration::from_millis(c as u64));
                    }
                    let reply = infer(&mut ws, r.clone()).unwrap();
                    let Some(Item::Float(v)) = reply.get("value") else {
                        panic!("no value")
                    };
                    out.push((floats(reply.get("actions")).1, *v));
                }
                out
            })
        })
        .collect();
    let results: Vec<Vec<(Vec<f32>, f64)>> =
        clients.into_iter().map(|h| h.join().unwrap()).collect();
    for (c, r) in results.iter().enumerate() {
        assert_eq!(r.len(), n, "client {c}");
        assert_eq!(r, &results[0], "client {c} differs from client 0");
    }
    // Client 0's replies are those of one connection: a few checked in-process.
    let mut pol = Policy::load(&f.policy).unwrap();
    let instruction = pol.meta().instructions[0].clone();
    let v = eng.value.as_ref().unwrap();
    let mut live = LiveEpisode::new(&v.cfg);
    for (k, (actions, value)) in results[0].iter().enumerate() {
        let obs = &f.frames[k % 7];
        let served = served(obs, &run.spec, &f.cameras);
        live.push(eng.live_frame(&served, &run.spec).unwrap(), &v.cfg)
            .unwrap();
        if [0, 1, 2, 50, 199].contains(&k) {
            pol.reset(Engine::noise_seed(7, k as u64));
            let want = pol
                .predict_action_chunk(&low_dim(obs), &instruction)
                .unwrap();
            assert_eq!(*actions, want.concat(), "request {k}");
            let want = live.estimate(&v.model, &v.cfg, &instruction).unwrap().value;
            assert_eq!(*value, want, "request {k}");
        }
    }
    run.stop();
}

#[test]
fn shutdown_closes_connections_with_going_away() {
    let f = fixture();
    let run = start(engine(false, false), ServeConfig::default());
    let (mut ws, _) = connect(run.addr);
    let good = encode(&request(&f.frames[0], &run.spec, &f.cameras));
    assert!(infer(&mut ws, good).is_ok());
    let stopper = std::thread::spawn({
        let stop = run.stop.clone();
        move || stop.trigger()
    });
    let mut code = None;
    loop {
        match ws.read() {
            Ok(Message::Close(c)) => code = c.map(|c| u16::from(c.code)),
            Ok(_) => {}
            Err(_) => break,
        }
    }
    assert_eq!(code, Some(1001));
    stopper.join().unwrap();
    run.handle.join().unwrap();
    assert!(TcpStream::connect(run.addr).is_err(), "no longer listening");
}

/// Beyond `max_connections` a client is answered 503 over HTTP; once a connection closes,
/// the next client is served again.
#[test]
fn connections_beyond_the_limit_are_refused_until_one_closes() {
    let run = start(
        engine(false, false),
        ServeConfig {
            max_connections: 1,
            ..ServeConfig::default()
        },
    );
    let (first, _) = connect(run.addr);
    match tungstenite::connect(format!("ws://{}", run.addr)) {
        Err(tungstenite::Error::Http(r)) => assert_eq!(r.status().as_u16(), 503),
        other => panic!("expected 503, got {:?}", other.map(|_| ())),
    }
    drop(first);
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
    loop {
        match tungstenite::connect(format!("ws://{}", run.addr)) {
            Ok((mut ws, _)) => {
                assert!(matches!(ws.read().unwrap(), Message::Binary(_)));
                break;
            }
            Err(_) if std::time::Instant::now() < deadline => {
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
            Err(e) => panic!("still refused after the first client left: {e}"),
        }
    }
    run.stop();
}
