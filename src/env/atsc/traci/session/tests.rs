//! The session against a scripted fake SUMO in memory: it decodes each
//! message the session writes and answers with what its script says (good
//! answers, or broken ones), so every check of the session runs without
//! SUMO. One test runs over loopback TCP, the instance SUMO uses.

use super::*;
use crate::env::atsc::traci::codec::{Status, StatusKind};
use std::collections::VecDeque;

fn be32(n: i32) -> [u8; 4] {
    n.to_be_bytes()
}

/// What the fake SUMO answers to one message: the commands it decoded.
type Script = Box<dyn FnMut(&[Command]) -> Vec<u8>>;

/// An in-memory SUMO: writes are collected until a whole message has
/// arrived, then the script's answer (raw bytes, length prefix included)
/// can be read. Reading with nothing to read is the end of the stream.
struct FakeSumo {
    script: Script,
    incoming: Vec<u8>,
    /// Every message received, bytes as sent.
    received: Vec<Vec<u8>>,
    outgoing: VecDeque<u8>,
    /// Reads fail with this kind instead of returning data.
    read_error: Option<std::io::ErrorKind>,
}

impl FakeSumo {
    fn new(script: impl FnMut(&[Command]) -> Vec<u8> + 'static) -> Self {
        Self {
            script: Box::new(script),
            incoming: Vec::new(),
            received: Vec::new(),
            outgoing: VecDeque::new(),
            read_error: None,
        }
    }
}

impl Write for FakeSumo {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.incoming.extend_from_slice(buf);
        while self.incoming.len() >= 4 {
            let n = u32::from_be_bytes([
                self.incoming[0],
                self.incoming[1],
                self.incoming[2],
                self.incoming[3],
            ]) as usize;
            if self.incoming.len() < n {
                break;
            }
            let msg: Vec<u8> = self.incoming.drain(..n).collect();
            let mut cmds = Vec::new();
            let mut at = 4;
            while at < msg.len() {
                let (c, used) = Command::decode(&msg[at..]).expect("the session sends commands");
                cmds.push(c);
                at += used;
            }
            self.received.push(msg);
            let answer = (self.script)(&cmds);
            self.outgoing.extend(answer);
        }
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Read for FakeSumo {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        if let Some(k) = self.read_error {
            return Err(k.into());
        }
        let n = buf.len().min(self.outgoing.len());
        for (b, x) in buf.iter_mut().zip(self.outgoing.drain(..n)) {
            *b = x;
        }
        Ok(n)
    }
}

/// A whole message from answers (length prefix + bytes).
fn message(body: &[u8]) -> Vec<u8> {
    [&((body.len() + 4) as u32).to_be_bytes()[..], body].concat()
}

fn ok(command: u8, description: &str) -> Response {
    Response::Status(Status {
        command,
        kind: StatusKind::Ok,
        description: description.into(),
    })
}

/// A well-behaved SUMO: answers every command OK; steps report `subs`
/// (computed from the commands of the message, e.g. the states set).
fn obliging(
    mut step: impl FnMut(&[Command]) -> Vec<SubscriptionResult> + 'static,
) -> impl FnMut(&[Command]) -> Vec<u8> {
    move |cmds| {
        let mut out = Vec::new();
        for c in cmds {
            let r = match c {
                Command::GetVersion => Response::Version {
                    api: 20,
                    sumo: "SUMO 1.15.0".into(),
                },
                Command::SimulationStep { .. } => Response::Step(step(cmds)),
                Command::Get {
                    domain,
                    var,
                    object,
                } => Response::Value {
                    domain: *domain,
                    var: *var,
                    object: object.clone(),
                    value: match var {
                        Var::TlState => Value::String("GGgr".into()),
                        _ => Value::StringList(vec!["a_0".into(), "b_0".into()]),
                    },
                },
                Command::Subscribe {
                    domain,
                    object,
                    vars,
                    ..
                } => Response::Subscribed(SubscriptionResult {
                    domain: *domain,
                    object: object.clone(),
                    values: vars.iter().map(|&v| (v, Ok(Value::Int(1)))).collect(),
                }),
                c => ok(c.id(), ""),
            };
            r.encode(c, &mut out).unwrap();
        }
        message(&out)
    }
}

fn session(script: impl FnMut(&[Command]) -> Vec<u8> + 'static) -> Session<FakeSumo> {
    Session::new(FakeSumo::new(script), Duration::from_secs(7))
}

#[test]
fn version_check() {
    let mut s = session(obliging(|_| Vec::new()));
    assert_eq!(s.check_version().unwrap(), "SUMO 1.15.0");
    assert_eq!(s.stream.received, [[0, 0, 0, 6, 2, 0x00]]);
    // Another API version is refused, naming both.
    let mut s = session(|cmds| {
        let mut out = Vec::new();
        Response::Version {
            api: 21,
            sumo: "SUMO 1.20.0".into(),
        }
        .encode(&cmds[0], &mut out)
        .unwrap();
        message(&out)
    });
    let e = s.check_version().unwrap_err();
    assert!(matches!(e, TraciError::Version { got: 21, .. }), "{e}");
    assert!(e.to_string().contains("SUMO 1.20.0"), "{e}");
}

#[test]
fn set_phase_travels_with_the_step_in_one_message() {
    let mut s = session(obliging(|_| Vec::new()));
    s.set_phase("nt1", 7);
    s.step_unconfirmed(5.0).unwrap();
    // The documentation's layouts: setPhase = [15][0xc2][0x22]["nt1"]
    // [int 0x09][7]; simulationStep = [10][0x02][double 5.0]; the message
    // length 4 + 15 + 10.
    let want: Vec<u8> = [
        &be32(29)[..],
        &[15, 0xc2, 0x22],
        &be32(3),
        b"nt1",
        &[0x09],
        &be32(7),
        &[10, 0x02],
        &5.0f64.to_be_bytes(),
    ]
    .concat();
    assert_eq!(s.stream.received, [want]);
}

/// Signal-state subscription answers: the last state each signal was set
/// to in the message, else "r".
fn states_set(cmds: &[Command], ids: &[&str]) -> Vec<SubscriptionResult> {
    ids.iter()
        .map(|id| {
            let state = cmds
                .iter()
                .rev()
                .find_map(|c| match c {
                    Command::SetTl {
                        tls,
                        set: TlSet::State(s),
                    } if tls == id => Some(s.clone()),
                    _ => None,
                })
                .unwrap_or_else(|| "r".into());
            SubscriptionResult {
                domain: Domain::TrafficLight,
                object: (*id).into(),
                values: vec![
                    (Var::TlCurrentPhase, Ok(Value::Int(4))),
                    (Var::TlState, Ok(Value::String(state))),
                ],
            }
        })
        .collect()
}

#[test]
fn subscriptions_are_refreshed_by_each_step() {
    let mut s = session(obliging(|cmds| states_set(cmds, &["nt2", "nt1"])));
    let tl = s
        .subscribe(
            Domain::TrafficLight,
            vec!["nt1".into(), "nt2".into()],
            vec![Var::TlCurrentPhase, Var::TlState],
        )
        .unwrap();
    // The subscribe answers' values: ints 1.
    assert_eq!(
        (s.subscription(tl).get(0, 0), s.subscription(tl).get(1, 0)),
        (1.0, 1.0)
    );
    // Subscribing sent one message with one command per object.
    assert_eq!(s.stream.received.len(), 1);
    s.set_tl_state("nt2", "GGgr");
    s.step(1.0).unwrap();
    let sub = s.subscription(tl);
    assert_eq!(sub.len(), 2);
    // Answers in another order than subscribed land on their objects.
    assert_eq!((sub.get(0, 0), sub.text(0, 1)), (4.0, "r"));
    assert_eq!((sub.get(1, 0), sub.text(1, 1)), (4.0, "GGgr"));
    assert!(sub.get(1, 1).is_nan());
    // An empty subscription sends nothing.
    let empty = s
        .subscribe(Domain::Lane, Vec::new(), vec![Var::HaltingNumber])
        .unwrap();
    assert!(s.subscription(empty).is_empty());
    assert_eq!(s.stream.received.len(), 2);
    // No variables, or too many: refused before anything is sent.
    for n in [0, 256] {
        let e = s
            .subscribe(Domain::Lane, vec!["a".into()], vec![Var::HaltingNumber; n])
            .unwrap_err();
        assert!(e.to_string().contains("1..=255"), "{e}");
    }
    assert_eq!(s.stream.received.len(), 2);
}

#[test]
fn queued_commands_need_a_one_second_step() {
    let mut s = session(obliging(|_| Vec::new()));
    s.set_tl_state("nt1", "GGgr");
    let e = s.step(5.0).unwrap_err();
    assert!(e.to_string().contains("one-step"), "{e}");
    assert!(s.stream.received.is_empty());
    // The command is still queued: it travels with the next one-step step.
    s.step(1.0).unwrap();
    let (c, _) = Command::decode(&s.stream.received[0][4..]).unwrap();
    assert!(matches!(c, Command::SetTl { .. }));
    // Nothing queued: a multi-second step is fine.
    s.step(10.0).unwrap();
    // Get commands and the lists they return.
    assert_eq!(s.controlled_lanes("nt1").unwrap(), ["a_0", "b_0"]);
    assert_eq!(s.id_list(Domain::Lane).unwrap(), ["a_0", "b_0"]);
    assert_eq!(s.tl_state("nt1").unwrap(), "GGgr");
}

/// SUMO 1.15 on a multi-second step: the set commands' statuses are
/// dropped, only the step's status and result arrive.
#[test]
fn unconfirmed_steps_accept_dropped_statuses() {
    let mut s = session(|cmds: &[Command]| {
        let mut out = Vec::new();
        let step = cmds.last().unwrap();
        Response::Step(Vec::new()).encode(step, &mut out).unwrap();
        message(&out)
    });
    s.set_phase("nt1", 3);
    s.set_phase("nt2", 4);
    s.step_unconfirmed(5.0).unwrap();
    // The same dropped statuses on a one-second step are a violation.
    s.set_phase("nt1", 3);
    let e = s.step_unconfirmed(6.0).unwrap_err();
    assert!(matches!(e, TraciError::Malformed(_)), "{e}");
}

/// A SUMO that refuses every set command with an error message.
fn refusing(cmds: &[Command]) -> Vec<u8> {
    let mut out = Vec::new();
    for c in cmds {
        let r = match c {
            Command::SetTl { tls, .. } => Response::Status(Status {
                command: c.id(),
                kind: StatusKind::Error,
                description: format!("Traffic light '{tls}' is not known"),
            }),
            Command::SimulationStep { .. } => Response::Step(Vec::new()),
            c => ok(c.id(), ""),
        };
        r.encode(c, &mut out).unwrap();
    }
    message(&out)
}

#[test]
fn sumos_refusal_is_an_error_with_its_message() {
    let mut s = session(refusing);
    s.set_tl_state("nt99", "GGgr");
    match s.step(1.0) {
        Err(TraciError::Status { cmd, kind, message }) => {
            assert_eq!((cmd, kind), (0xc2, "an error"));
            assert!(message.contains("nt99"), "{message}");
        }
        other => panic!("{other:?}"),
    }
    // The session goes on: nothing stays queued from the failed exchange.
    s.step(2.0).unwrap();
    assert_eq!(s.stream.received[1].len(), 4 + 10);
    // A status naming another command.
    let mut s = session(|_: &[Command]| message(&[7, 0x7f, 0, 0, 0, 0, 0]));
    assert!(matches!(s.step(1.0), Err(TraciError::Malformed(_))));
    // A subscription error names the object and variable.
    let mut s = session(|cmds: &[Command]| {
        let mut out = Vec::new();
        Response::Subscribed(SubscriptionResult {
            domain: Domain::Lane,
            object: "a_0".into(),
            values: vec![(Var::WaitingTime, Err("no such lane".into()))],
        })
        .encode(&cmds[0], &mut out)
        .unwrap();
        message(&out)
    });
    let e = s
        .subscribe(Domain::Lane, vec!["a_0".into()], vec![Var::WaitingTime])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("a_0") && e.contains("0x7a") && e.contains("no such lane"),
        "{e}"
    );
}

#[test]
fn step_answers_for_unknown_objects_or_variables_are_violations() {
    let bad = [
        // An object nobody subscribed.
        SubscriptionResult {
            domain: Domain::TrafficLight,
            object: "nt9".into(),
            values: vec![(Var::TlState, Ok(Value::String("r".into())))],
        },
        // Another variable than subscribed.
        SubscriptionResult {
            domain: Domain::TrafficLight,
            object: "nt1".into(),
            values: vec![(Var::TlCurrentPhase, Ok(Value::Int(1)))],
        },
        // A string list where a number or state belongs.
        SubscriptionResult {
            domain: Domain::TrafficLight,
            object: "nt1".into(),
            values: vec![(Var::TlState, Ok(Value::StringList(Vec::new())))],
        },
        // A domain with no subscription.
        SubscriptionResult {
            domain: Domain::Lane,
            object: "nt1".into(),
            values: vec![(Var::TlState, Ok(Value::String("r".into())))],
        },
    ];
    for b in bad {
        let answer = b.clone();
        let mut s = session(obliging(move |cmds| {
            if matches!(cmds[0], Command::Subscribe { .. }) {
                Vec::new()
            } else {
                vec![answer.clone()]
            }
        }));
        s.subscribe(Domain::TrafficLight, vec!["nt1".into()], vec![Var::TlState])
            .unwrap();
        let e = s.step(1.0).unwrap_err();
        assert!(matches!(e, TraciError::Malformed(_)), "{b:?}: {e}");
    }
}

#[test]
fn short_reads_oversized_lengths_and_timeouts() {
    // The answer ends inside the message: SUMO closed the connection.
    let mut s = session(|_: &[Command]| {
        let mut m = message(&[7, 0x02, 0, 0, 0, 0, 0, 0, 0, 0, 0]);
        m.truncate(9);
        m
    });
    assert!(matches!(s.step(1.0), Err(TraciError::Closed)));
    // Nothing at all.
    let mut s = session(|_: &[Command]| Vec::new());
    assert!(matches!(s.check_version(), Err(TraciError::Closed)));
    // A length of 4 GB: refused before any allocation or further read.
    let mut s = session(|_: &[Command]| vec![0xff, 0xff, 0xff, 0xff]);
    match s.step(1.0) {
        Err(TraciError::MessageLength { len }) => assert_eq!(len, u32::MAX as usize),
        other => panic!("{other:?}"),
    }
    assert!(s.inbuf.capacity() < MAX_MESSAGE);
    // A length below the prefix's own 4 bytes.
    let mut s = session(|_: &[Command]| vec![0, 0, 0, 3]);
    assert!(matches!(
        s.step(1.0),
        Err(TraciError::MessageLength { len: 3 })
    ));
    // A well-framed message whose step answer is cut short inside.
    let mut s = session(|_: &[Command]| message(&[7, 0x02, 0, 0, 0, 0, 0, 0, 0]));
    assert!(matches!(s.step(1.0), Err(TraciError::Truncated { .. })));
    // A read that times out names the limit.
    let mut s = session(obliging(|_| Vec::new()));
    s.stream.read_error = Some(std::io::ErrorKind::WouldBlock);
    let e = s.step(1.0).unwrap_err();
    assert!(
        matches!(e, TraciError::Timeout(d) if d == Duration::from_secs(7)),
        "{e}"
    );
}

#[test]
fn close_drops_queued_commands() {
    let mut s = session(obliging(|_| Vec::new()));
    s.set_phase("nt1", 1);
    s.close().unwrap();
    assert_eq!(s.stream.received, [[0, 0, 0, 6, 2, 0x7f]]);
}

#[test]
fn tcp_is_one_instance() {
    // A fake SUMO on loopback: record the message, answer the step.
    use std::net::TcpListener;
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap();
    let server = std::thread::spawn(move || {
        let (mut s, _) = l.accept().unwrap();
        let mut len = [0u8; 4];
        s.read_exact(&mut len).unwrap();
        let mut rest = vec![0u8; u32::from_be_bytes(len) as usize - 4];
        s.read_exact(&mut rest).unwrap();
        let mut answer = Vec::new();
        Response::Step(Vec::new())
            .encode(&Command::SimulationStep { target: 1.0 }, &mut answer)
            .unwrap();
        s.write_all(&message(&answer)).unwrap();
        [&len[..], &rest].concat()
    });
    let stream = TcpStream::connect(addr).unwrap();
    let mut c = Client::tcp(stream, Duration::from_secs(10)).unwrap();
    c.step(1.0).unwrap();
    let want: Vec<u8> = [&be32(14)[..], &[10, 0x02], &1.0f64.to_be_bytes()].concat();
    assert_eq!(server.join().unwrap(), want);
}
