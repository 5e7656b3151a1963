//! The codec against hand-written bytes of SUMO's documented layouts
//! ("TraCI/Protocol", the command pages), round trips, and hostile input.

use super::*;
use proptest::prelude::*;

fn be32(n: i32) -> [u8; 4] {
    n.to_be_bytes()
}

fn enc(c: &Command) -> Vec<u8> {
    let mut out = Vec::new();
    c.encode(&mut out).unwrap();
    out
}

/// Status answer: length, id, result, description string.
fn status(id: u8, result: u8, msg: &str) -> Vec<u8> {
    let mut v = vec![(7 + msg.len()) as u8, id, result];
    v.extend_from_slice(&be32(msg.len() as i32));
    v.extend_from_slice(msg.as_bytes());
    v
}

// --- Commands: each one's bytes written out by hand ----------------------

#[test]
fn get_version_and_close_are_bare_commands() {
    assert_eq!(enc(&Command::GetVersion), [2, 0x00]);
    assert_eq!(enc(&Command::Close), [2, 0x7f]);
}

#[test]
fn simulation_step_bytes() {
    // [10][0x02][double 5.0]
    let want = [10, 0x02, 0x40, 0x14, 0, 0, 0, 0, 0, 0];
    assert_eq!(enc(&Command::SimulationStep { target: 5.0 }), want);
}

#[test]
fn set_state_phase_and_duration_bytes() {
    // setRedYellowGreenState("nt1", "GGgr"): [19][0xc2][0x20]["nt1"]
    // [string 0x0c]["GGgr"]
    let want: Vec<u8> = [
        &[19u8, 0xc2, 0x20][..],
        &be32(3),
        b"nt1",
        &[0x0c],
        &be32(4),
        b"GGgr",
    ]
    .concat();
    let c = Command::SetTl {
        tls: "nt1".into(),
        set: TlSet::State("GGgr".into()),
    };
    assert_eq!(enc(&c), want);
    // setPhase("nt1", 7): [15][0xc2][0x22]["nt1"][int 0x09][7]
    let want: Vec<u8> = [&[15u8, 0xc2, 0x22][..], &be32(3), b"nt1", &[0x09], &be32(7)].concat();
    let c = Command::SetTl {
        tls: "nt1".into(),
        set: TlSet::Phase(7),
    };
    assert_eq!(enc(&c), want);
    // setPhaseDuration("nt1", 2.0): [19][0xc2][0x24]["nt1"][double 0x0b][2.0]
    let want: Vec<u8> = [
        &[19u8, 0xc2, 0x24][..],
        &be32(3),
        b"nt1",
        &[0x0b, 0x40, 0, 0, 0, 0, 0, 0, 0],
    ]
    .concat();
    let c = Command::SetTl {
        tls: "nt1".into(),
        set: TlSet::PhaseDuration(2.0),
    };
    assert_eq!(enc(&c), want);
}

#[test]
fn get_command_bytes() {
    // getControlledLanes("nt1"): [10][0xa2][0x26]["nt1"]
    let want: Vec<u8> = [&[10u8, 0xa2, 0x26][..], &be32(3), b"nt1"].concat();
    let c = Command::Get {
        domain: Domain::TrafficLight,
        var: Var::TlControlledLanes,
        object: "nt1".into(),
    };
    assert_eq!(enc(&c), want);
    // lane.getIDList(): [7][0xa3][0x00][""]
    let c = Command::Get {
        domain: Domain::Lane,
        var: Var::IdList,
        object: String::new(),
    };
    assert_eq!(enc(&c), [7, 0xa3, 0x00, 0, 0, 0, 0]);
    // getRedYellowGreenState("nt1"): [10][0xa2][0x20]["nt1"]
    let c = Command::Get {
        domain: Domain::TrafficLight,
        var: Var::TlState,
        object: "nt1".into(),
    };
    assert_eq!(
        enc(&c),
        [&[10u8, 0xa2, 0x20][..], &be32(3), b"nt1"].concat()
    );
}

#[test]
fn subscribe_bytes() {
    // lanearea subscription of "d": [26][0xdd][begin 0.0][end 1e9]["d"]
    // [2 variables][0x10][0x14]
    let want: Vec<u8> = [
        &[26u8, 0xdd][..],
        &[0; 8],
        &[0x41, 0xcd, 0xcd, 0x65, 0, 0, 0, 0],
        &be32(1),
        b"d",
        &[2, 0x10, 0x14],
    ]
    .concat();
    let c = Command::Subscribe {
        domain: Domain::LaneArea,
        begin: SUBSCRIBE_BEGIN,
        end: SUBSCRIBE_END,
        object: "d".into(),
        vars: vec![Var::VehicleNumber, Var::HaltingNumber],
    };
    assert_eq!(enc(&c), want);
    // The lane and signal subscriptions the environment sends.
    let c = Command::Subscribe {
        domain: Domain::Lane,
        begin: 0.0,
        end: 1e9,
        object: "a_0".into(),
        vars: vec![Var::HaltingNumber, Var::WaitingTime, Var::VehicleNumber],
    };
    let b = enc(&c);
    assert_eq!((b[0], b[1]), (29, 0xd3));
    assert_eq!(&b[25..], [3, 0x14, 0x7a, 0x10]);
    let c = Command::Subscribe {
        domain: Domain::TrafficLight,
        begin: 0.0,
        end: 1e9,
        object: "nt1".into(),
        vars: vec![Var::TlCurrentPhase, Var::TlState],
    };
    let b = enc(&c);
    assert_eq!((b[0], b[1]), (28, 0xd2));
    assert_eq!(&b[25..], [2, 0x28, 0x20]);
}

#[test]
fn screenshot_bytes() {
    // gui.screenshot("View #0", "a.png", -1, -1): [len][0xcc][0xa5]
    // ["View #0"][compound 0x0f][int 3][string "a.png"][int -1][int -1];
    // payload 1 + 11 + 1 + 4 + 10 + 5 + 5 = 37, length byte 39.
    let want: Vec<u8> = [
        &[39u8, 0xcc, 0xa5][..],
        &be32(7),
        b"View #0",
        &[0x0f],
        &be32(3),
        &[0x0c],
        &be32(5),
        b"a.png",
        &[0x09],
        &be32(-1),
        &[0x09],
        &be32(-1),
    ]
    .concat();
    let c = Command::Screenshot {
        view: "View #0".into(),
        file: "a.png".into(),
        width: -1,
        height: -1,
    };
    assert_eq!(enc(&c), want);
    assert_eq!(Command::decode(&want).unwrap(), (c.clone(), want.len()));
    // Its answer is the status alone.
    let ok = status(0xcc, 0x00, "");
    assert_eq!(
        Response::decode(&ok, &c).unwrap().0,
        Response::Status(Status {
            command: 0xcc,
            kind: StatusKind::Ok,
            description: String::new()
        })
    );
    // Another GUI variable (zoom, 0xa0) is not one the codec knows.
    let mut zoom = want.clone();
    zoom[2] = 0xa0;
    assert!(Command::decode(&zoom).is_err());
}

#[test]
fn long_commands_use_the_zero_length_form() {
    // A 300-byte signal state: payload 1 + 7 + 1 + 4 + 300 = 313 bytes, so
    // the command is [0][u32 319][0xc2][payload].
    let state = "r".repeat(300);
    let b = enc(&Command::SetTl {
        tls: "nt1".into(),
        set: TlSet::State(state.clone()),
    });
    assert_eq!(b.len(), 319);
    assert_eq!(&b[..6], [&[0u8][..], &be32(319), &[0xc2]].concat());
    let (c, used) = Command::decode(&b).unwrap();
    assert_eq!(used, 319);
    assert_eq!(
        c,
        Command::SetTl {
            tls: "nt1".into(),
            set: TlSet::State(state)
        }
    );
    // 253 payload bytes is the longest short form (length byte 255).
    let b = enc(&Command::SetTl {
        tls: "nt1".into(),
        set: TlSet::State("r".repeat(240)),
    });
    assert_eq!((b[0], b.len()), (255, 255));
}

#[test]
fn subscriptions_of_no_or_too_many_variables_are_refused() {
    for n in [0, 256] {
        let c = Command::Subscribe {
            domain: Domain::Lane,
            begin: 0.0,
            end: 1e9,
            object: "a".into(),
            vars: vec![Var::VehicleNumber; n],
        };
        let e = c.encode(&mut Vec::new()).unwrap_err().to_string();
        assert!(e.contains("1..=255"), "{e}");
    }
}

// --- Responses: SUMO's answers written out by hand -----------------------

#[test]
fn version_response_from_the_protocol_layout() {
    // status(0x00 OK, "") + [len][0x00][int 20]["SUMO 1.15.0"]
    let mut b = status(0x00, 0x00, "");
    let text = b"SUMO 1.15.0";
    b.push((1 + 1 + 4 + 4 + text.len()) as u8);
    b.push(0x00);
    b.extend_from_slice(&be32(20));
    b.extend_from_slice(&be32(text.len() as i32));
    b.extend_from_slice(text);
    let (r, used) = Response::decode(&b, &Command::GetVersion).unwrap();
    assert_eq!(used, b.len());
    assert_eq!(
        r,
        Response::Version {
            api: 20,
            sumo: "SUMO 1.15.0".into()
        }
    );
    let mut again = Vec::new();
    r.encode(&Command::GetVersion, &mut again).unwrap();
    assert_eq!(again, b);
}

fn set_nt1() -> Command {
    Command::SetTl {
        tls: "nt1".into(),
        set: TlSet::State("GGgr".into()),
    }
}

#[test]
fn refusals_carry_sumos_message() {
    let b = status(0xc2, 0xff, "Traffic light 'x' is not known");
    let (r, _) = Response::decode(&b, &set_nt1()).unwrap();
    let Response::Status(s) = r else {
        panic!("{r:?}")
    };
    assert_eq!(s.kind, StatusKind::Error);
    match s.check() {
        Err(TraciError::Status { cmd, kind, message }) => {
            assert_eq!((cmd, kind), (0xc2, "an error"));
            assert_eq!(message, "Traffic light 'x' is not known");
        }
        other => panic!("{other:?}"),
    }
    let b = status(0xc2, 0x01, "");
    let (r, _) = Response::decode(&b, &set_nt1()).unwrap();
    assert!(matches!(
        r,
        Response::Status(Status {
            kind: StatusKind::NotImplemented,
            ..
        })
    ));
    // A refused get has no value after its status.
    let b = status(0xa2, 0xff, "no");
    let get = Command::Get {
        domain: Domain::TrafficLight,
        var: Var::TlState,
        object: "x".into(),
    };
    assert_eq!(Response::decode(&b, &get).unwrap().1, b.len());
    // A status for another command, or an unknown result byte, is a
    // protocol violation.
    let b = status(0xc2, 0x00, "");
    assert!(matches!(
        Response::decode(&b, &Command::SimulationStep { target: 1.0 }),
        Err(TraciError::Malformed(_))
    ));
    let b = status(0xc2, 0x05, "");
    assert!(matches!(
        Response::decode(&b, &set_nt1()),
        Err(TraciError::Malformed(_))
    ));
}

/// One lane-area subscription answer: id, 2 variables as ints.
pub(super) fn sub_response(obj: &str, veh: i32, halt: i32) -> Vec<u8> {
    let mut body = Vec::new();
    body.extend_from_slice(&be32(obj.len() as i32));
    body.extend_from_slice(obj.as_bytes());
    body.push(2);
    for (v, x) in [(0x10u8, veh), (0x14, halt)] {
        body.extend_from_slice(&[v, 0x00, 0x09]);
        body.extend_from_slice(&be32(x));
    }
    let mut v = vec![(2 + body.len()) as u8, 0xed];
    v.extend_from_slice(&body);
    v
}

fn lanearea(obj: &str, veh: i32, halt: i32) -> SubscriptionResult {
    SubscriptionResult {
        domain: Domain::LaneArea,
        object: obj.into(),
        values: vec![
            (Var::VehicleNumber, Ok(Value::Int(veh))),
            (Var::HaltingNumber, Ok(Value::Int(halt))),
        ],
    }
}

#[test]
fn step_response_holds_every_subscription_answer() {
    let mut b = status(0x02, 0x00, "");
    b.extend_from_slice(&be32(2));
    b.extend(sub_response("nt2_nt1_1", 7, 3));
    b.extend(sub_response("np1_nt1_0", 4, 0));
    let step = Command::SimulationStep { target: 5.0 };
    let (r, used) = Response::decode(&b, &step).unwrap();
    assert_eq!(used, b.len());
    assert_eq!(
        r,
        Response::Step(vec![
            lanearea("nt2_nt1_1", 7, 3),
            lanearea("np1_nt1_0", 4, 0)
        ])
    );
    let mut again = Vec::new();
    r.encode(&step, &mut again).unwrap();
    assert_eq!(again, b);
}

#[test]
fn subscription_error_and_string_values() {
    // A signal subscription answer: phase int 3, then an error string for
    // the state: [len][0xe2]["nt1"][2][0x28 OK int 3][0x20 0xff string "bad"]
    let mut body = be32(3).to_vec();
    body.extend_from_slice(b"nt1");
    body.extend_from_slice(&[2, 0x28, 0x00, 0x09]);
    body.extend_from_slice(&be32(3));
    body.extend_from_slice(&[0x20, 0xff, 0x0c]);
    body.extend_from_slice(&be32(3));
    body.extend_from_slice(b"bad");
    let mut b = status(0xd2, 0x00, "");
    b.push((2 + body.len()) as u8);
    b.push(0xe2);
    b.extend(body);
    let sub = Command::Subscribe {
        domain: Domain::TrafficLight,
        begin: 0.0,
        end: 1e9,
        object: "nt1".into(),
        vars: vec![Var::TlCurrentPhase, Var::TlState],
    };
    let (r, _) = Response::decode(&b, &sub).unwrap();
    assert_eq!(
        r,
        Response::Subscribed(SubscriptionResult {
            domain: Domain::TrafficLight,
            object: "nt1".into(),
            values: vec![
                (Var::TlCurrentPhase, Ok(Value::Int(3))),
                (Var::TlState, Err("bad".into())),
            ],
        })
    );
    // The same answer to a lane subscription is of the wrong domain.
    let lane = Command::Subscribe {
        domain: Domain::Lane,
        begin: 0.0,
        end: 1e9,
        object: "nt1".into(),
        vars: vec![Var::TlCurrentPhase, Var::TlState],
    };
    let b2 = [status(0xd3, 0, ""), b[7..].to_vec()].concat();
    assert!(matches!(
        Response::decode(&b2, &lane),
        Err(TraciError::Malformed(_))
    ));
}

#[test]
fn string_list_response() {
    let mut b = status(0xa2, 0x00, "");
    let mut body = vec![0x26];
    body.extend_from_slice(&be32(3));
    body.extend_from_slice(b"nt1");
    body.push(0x0e);
    body.extend_from_slice(&be32(2));
    for s in ["a_0", "b_1"] {
        body.extend_from_slice(&be32(3));
        body.extend_from_slice(s.as_bytes());
    }
    b.push((2 + body.len()) as u8);
    b.push(0xb2);
    b.extend(body);
    let get = Command::Get {
        domain: Domain::TrafficLight,
        var: Var::TlControlledLanes,
        object: "nt1".into(),
    };
    let (r, _) = Response::decode(&b, &get).unwrap();
    assert_eq!(
        r,
        Response::Value {
            domain: Domain::TrafficLight,
            var: Var::TlControlledLanes,
            object: "nt1".into(),
            value: Value::StringList(vec!["a_0".into(), "b_1".into()]),
        }
    );
    // The answer for another variable is a protocol violation.
    let other = Command::Get {
        domain: Domain::TrafficLight,
        var: Var::TlState,
        object: "nt1".into(),
    };
    assert!(matches!(
        Response::decode(&b, &other),
        Err(TraciError::Malformed(_))
    ));
}

#[test]
fn truncated_and_hostile_inputs_are_errors() {
    let step = Command::SimulationStep { target: 1.0 };
    // A subscription answer cut short.
    let mut b = status(0x02, 0x00, "");
    b.extend_from_slice(&be32(1));
    let full = sub_response("np1_nt1_0", 1, 1);
    b.extend_from_slice(&full[..full.len() - 2]);
    assert!(matches!(
        Response::decode(&b, &step),
        Err(TraciError::Truncated { .. })
    ));
    // A count of 2^31 - 1 answers with none present: an error, at once.
    let mut b = status(0x02, 0x00, "");
    b.extend_from_slice(&be32(i32::MAX));
    assert!(Response::decode(&b, &step).is_err());
    // A negative count.
    let mut b = status(0x02, 0x00, "");
    b.extend_from_slice(&be32(-1));
    assert!(matches!(
        Response::decode(&b, &step),
        Err(TraciError::Malformed(_))
    ));
    // A string list claiming 2^31 - 1 strings in 8 bytes: refused before
    // any allocation.
    let mut b = status(0xa3, 0x00, "");
    let body = [&[0x00u8][..], &be32(0), &[0x0e], &be32(i32::MAX), &[0; 8]].concat();
    b.push((2 + body.len()) as u8);
    b.push(0xb3);
    b.extend(body);
    let ids = Command::Get {
        domain: Domain::Lane,
        var: Var::IdList,
        object: String::new(),
    };
    assert!(matches!(
        Response::decode(&b, &ids),
        Err(TraciError::Truncated { .. })
    ));
    // A string longer than the bytes that follow; a negative length.
    let b = [&[11u8, 0x02, 0x00][..], &be32(1000), b"abcd"].concat();
    assert!(matches!(
        Response::decode(&b, &step),
        Err(TraciError::Truncated { .. })
    ));
    let b = [&[7u8, 0x02, 0x00][..], &be32(-5)].concat();
    assert!(matches!(
        Response::decode(&b, &step),
        Err(TraciError::Malformed(_))
    ));
    // Command lengths shorter than their own header.
    assert!(Command::decode(&[1, 0]).is_err());
    assert!(Command::decode(&[0, 0, 0, 0, 3, 9]).is_err());
    // A long form claiming 4 GB.
    assert!(matches!(
        Command::decode(&[0, 0x7f, 0xff, 0xff, 0xff, 0x02]),
        Err(TraciError::Truncated { .. })
    ));
    // Unknown command, stray bytes inside a command.
    assert!(matches!(
        Command::decode(&[2, 0x55]),
        Err(TraciError::Malformed(_))
    ));
    assert!(matches!(
        Command::decode(&[3, 0x7f, 0]),
        Err(TraciError::Malformed(_))
    ));
}

// --- Properties ---------------------------------------------------------

fn domain() -> impl Strategy<Value = Domain> {
    prop::sample::select(Domain::ALL.to_vec())
}

fn var() -> impl Strategy<Value = Var> {
    prop::sample::select(Var::ALL.to_vec())
}

/// Ids of any length up to 300 (past the short command form).
fn text() -> impl Strategy<Value = String> {
    prop_oneof!["[a-z0-9_]{0,12}", (0usize..300).prop_map(|n| "x".repeat(n))]
}

fn command() -> impl Strategy<Value = Command> {
    prop_oneof![
        Just(Command::GetVersion),
        Just(Command::Close),
        any::<f64>().prop_map(|target| Command::SimulationStep { target }),
        (text(), text()).prop_map(|(tls, s)| Command::SetTl {
            tls,
            set: TlSet::State(s)
        }),
        (text(), any::<i32>()).prop_map(|(tls, i)| Command::SetTl {
            tls,
            set: TlSet::Phase(i)
        }),
        (text(), any::<f64>()).prop_map(|(tls, d)| Command::SetTl {
            tls,
            set: TlSet::PhaseDuration(d)
        }),
        (domain(), var(), text()).prop_map(|(domain, var, object)| Command::Get {
            domain,
            var,
            object
        }),
        (
            domain(),
            any::<f64>(),
            any::<f64>(),
            text(),
            prop::collection::vec(var(), 1..40)
        )
            .prop_map(|(domain, begin, end, object, vars)| Command::Subscribe {
                domain,
                begin,
                end,
                object,
                vars
            }),
        (text(), text(), any::<i32>(), any::<i32>()).prop_map(|(view, file, width, height)| {
            Command::Screenshot {
                view,
                file,
                width,
                height,
            }
        }),
    ]
}

fn value() -> impl Strategy<Value = Value> {
    prop_oneof![
        any::<u8>().prop_map(Value::UByte),
        any::<i8>().prop_map(Value::Byte),
        any::<i32>().prop_map(Value::Int),
        any::<f64>().prop_map(Value::Double),
        text().prop_map(Value::String),
        prop::collection::vec(text(), 0..5).prop_map(Value::StringList),
    ]
}

fn subscription_result(domain: Domain) -> impl Strategy<Value = SubscriptionResult> {
    (
        text(),
        prop::collection::vec(
            (
                var(),
                prop_oneof![value().prop_map(Ok), text().prop_map(Err)],
            ),
            0..6,
        ),
    )
        .prop_map(move |(object, values)| SubscriptionResult {
            domain,
            object,
            values,
        })
}

fn refusal(command: u8) -> impl Strategy<Value = Response> {
    (
        prop::sample::select(vec![StatusKind::NotImplemented, StatusKind::Error]),
        text(),
    )
        .prop_map(move |(kind, description)| {
            Response::Status(Status {
                command,
                kind,
                description,
            })
        })
}

/// A command and an answer SUMO could give to it.
fn exchange() -> impl Strategy<Value = (Command, Response)> {
    command().prop_flat_map(|c| {
        let id = c.id();
        let answer: BoxedStrategy<Response> = match &c {
            Command::GetVersion => (any::<i32>(), text())
                .prop_map(|(api, sumo)| Response::Version { api, sumo })
                .boxed(),
            Command::SetTl { .. } | Command::Screenshot { .. } | Command::Close => text()
                .prop_map(move |description| {
                    Response::Status(Status {
                        command: id,
                        kind: StatusKind::Ok,
                        description,
                    })
                })
                .boxed(),
            Command::Get {
                domain,
                var,
                object,
            } => {
                let (domain, var, object) = (*domain, *var, object.clone());
                value()
                    .prop_map(move |value| Response::Value {
                        domain,
                        var,
                        object: object.clone(),
                        value,
                    })
                    .boxed()
            }
            Command::Subscribe { domain, .. } => subscription_result(*domain)
                .prop_map(Response::Subscribed)
                .boxed(),
            Command::SimulationStep { .. } => {
                prop::collection::vec(domain().prop_flat_map(subscription_result), 0..4)
                    .prop_map(Response::Step)
                    .boxed()
            }
        };
        (Just(c), prop_oneof![3 => answer, 1 => refusal(id)])
    })
}

/// Doubles may be NaN, so values compare by their Debug text and bytes.
fn same<T: std::fmt::Debug>(a: &T, b: &T) -> bool {
    format!("{a:?}") == format!("{b:?}")
}

proptest! {
    #[test]
    fn commands_round_trip(c in command(), tail in prop::collection::vec(any::<u8>(), 0..8)) {
        let mut b = enc(&c);
        let n = b.len();
        b.extend(tail);
        let (d, used) = Command::decode(&b).unwrap();
        prop_assert_eq!(used, n);
        prop_assert!(same(&c, &d), "{c:?} != {d:?}");
        prop_assert_eq!(enc(&d), &b[..n]);
    }

    #[test]
    fn responses_round_trip((c, r) in exchange()) {
        let mut b = Vec::new();
        r.encode(&c, &mut b).unwrap();
        let (d, used) = Response::decode(&b, &c).unwrap();
        prop_assert_eq!(used, b.len());
        prop_assert!(same(&r, &d), "{r:?} != {d:?}");
        let mut again = Vec::new();
        d.encode(&c, &mut again).unwrap();
        prop_assert_eq!(again, b);
    }

    #[test]
    fn random_bytes_never_panic(
        bytes in prop::collection::vec(any::<u8>(), 0..512),
        c in command(),
    ) {
        let _ = Command::decode(&bytes);
        let _ = Response::decode(&bytes, &c);
    }

    #[test]
    fn mutated_answers_never_panic(
        (c, r) in exchange(),
        flips in prop::collection::vec((any::<usize>(), any::<u8>()), 1..6),
        cut in any::<usize>(),
    ) {
        let mut b = Vec::new();
        r.encode(&c, &mut b).unwrap();
        for (i, x) in flips {
            let n = b.len();
            b[i % n] = x;
        }
        let _ = Response::decode(&b, &c);
        let _ = Response::decode(&b[..cut % (b.len() + 1)], &c);
        let mut cmd = enc(&c);
        let n = cmd.len();
        cmd[cut % n] ^= 0x5a;
        let _ = Command::decode(&cmd);
    }
}
