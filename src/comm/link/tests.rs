use super::*;
use crate::comm::quant::{QuantizedTensor, Quantizer};
use crate::comm::testutil::{LSTM_PARAMS, lstm_message, lstm_tensors, rng};
use crate::comm::wire::{Coding, Message, Payload, TensorMsg, decode_into, encode, encode_into};

#[test]
fn chain_graph() {
    let g = CommGraph::chain(4);
    assert_eq!(g.n_agents(), 4);
    assert_eq!(g.neighbours(0), &[(1, 1.0)]);
    assert_eq!(g.neighbours(2), &[(1, 1.0), (3, 1.0)]);
    assert_eq!(g.neighbours(9), &[]);
    assert_eq!(
        g.links(),
        vec![(0, 1), (1, 0), (1, 2), (2, 1), (2, 3), (3, 2)]
    );
    assert_eq!(g.weight(1, 2), Some(1.0));
    assert_eq!(g.weight(0, 2), None);
    assert!(CommGraph::chain(1).links().is_empty());
    assert_eq!(CommGraph::chain(8).links().len(), 14);
    assert_eq!(CommGraph::chain(0).n_agents(), 0);
}

#[test]
fn graph_validation() {
    use LinkError::*;
    let e = |v: Vec<Vec<(usize, f32)>>| CommGraph::from_neighbours(v).unwrap_err();
    assert!(matches!(e(vec![vec![(0, 1.0)]]), SelfLoop { agent: 0 }));
    assert!(matches!(
        e(vec![vec![(1, 1.0)]]),
        AgentOutOfRange { agent: 1, .. }
    ));
    assert!(matches!(
        e(vec![vec![(1, 1.0), (1, 2.0)], vec![]]),
        DuplicateNeighbour { .. }
    ));
    assert!(matches!(
        e(vec![vec![(1, f32::NAN)], vec![]]),
        BadWeight { .. }
    ));
    // A directed graph: 1 listens to 0 only.
    let g = CommGraph::from_neighbours(vec![vec![], vec![(0, 0.5)]]).unwrap();
    assert_eq!(g.links(), vec![(0, 1)]);
}

fn small_msg(sender: u32, round: u64) -> Vec<u8> {
    let m = Message {
        sender,
        round,
        tensors: vec![TensorMsg::quantized(
            vec![3],
            QuantizedTensor {
                n: 1,
                r: 0.5,
                levels: vec![1, 0, -1],
            },
        )],
    };
    encode(&m, Coding::Entropy).unwrap()
}

#[test]
fn network_delivers_and_counts_bytes() {
    let mut net = Network::chain(3);
    let b1 = small_msg(1, 0);
    assert_eq!(net.broadcast(1, &b1).unwrap(), 2);
    let b0 = small_msg(0, 0);
    net.send(0, 1, &b0).unwrap();
    assert_eq!(net.recv(0, 1), Some(b1.as_slice()));
    assert_eq!(net.recv(2, 1), Some(b1.as_slice()));
    assert_eq!(net.recv(1, 2), None);
    let got: Vec<(usize, f32, Vec<u8>)> = net
        .inbox(1)
        .unwrap()
        .map(|d| (d.from, d.weight, d.bytes.to_vec()))
        .collect();
    assert_eq!(got, vec![(0, 1.0, b0.clone())]);

    let s = net.stats();
    assert_eq!(s.messages(), 3);
    let bytes = 2 * b1.len() as u64 + b0.len() as u64;
    assert_eq!(s.total_bytes(), bytes);
    assert_eq!(s.total_bits(), 8 * bytes);
    assert_eq!(s.parameters_sent(), 9);
    assert_eq!(s.full_precision_bits(), 9 * 32);
    assert!((s.bits_per_parameter() - 8.0 * bytes as f64 / 9.0).abs() < 1e-12);
    assert_eq!(s.agents()[1].messages_sent, 2);
    assert_eq!(s.agents()[1].bytes_sent, 2 * b1.len() as u64);
    assert_eq!(s.agents()[1].messages_received, 1);
    assert_eq!(s.agents()[2].bytes_received, b1.len() as u64);
    let l = s.links().iter().find(|l| (l.from, l.to) == (1, 2)).unwrap();
    assert_eq!((l.messages, l.bytes, l.parameters), (1, b1.len() as u64, 3));
    // Unused links are listed with zeros.
    assert_eq!(s.links().len(), 4);

    net.clear();
    assert_eq!(net.inbox(1).unwrap().count(), 0);
    assert_eq!(net.recv(0, 1), None);
    net.reset_stats();
    assert_eq!(net.stats().messages(), 0);
    assert_eq!(net.stats().links().len(), 4);
}

#[test]
fn handed_over_broadcasts_deliver_what_copies_do() {
    let (mut copied, mut taken) = (Network::chain(3), Network::chain(3));
    for round in 0..3 {
        for from in 0..3u32 {
            let bytes = small_msg(from, round);
            copied.broadcast(from as usize, &bytes).unwrap();
            let mut buf = bytes.clone();
            let n = taken.broadcast_take(from as usize, &mut buf).unwrap();
            assert_eq!(n, if from == 1 { 2 } else { 1 });
            assert!(buf.is_empty());
        }
        for to in 0..3 {
            let a: Vec<_> = copied
                .inbox(to)
                .unwrap()
                .map(|d| (d.from, d.bytes.to_vec()))
                .collect();
            let b: Vec<_> = taken
                .inbox(to)
                .unwrap()
                .map(|d| (d.from, d.bytes.to_vec()))
                .collect();
            assert_eq!(a, b);
            assert!(!a.is_empty());
        }
    }
    assert_eq!(copied.stats().total_bytes(), taken.stats().total_bytes());
    assert_eq!(copied.stats().messages(), 12);
    assert_eq!(taken.stats().messages(), 12);
    // A rejected handover keeps the bytes with the caller.
    let mut wrong = small_msg(0, 9);
    assert!(taken.broadcast_take(1, &mut wrong).is_err());
    assert_eq!(wrong, small_msg(0, 9));
    assert_eq!(taken.stats().messages(), 12);
}

#[test]
fn network_rejects_bad_handovers() {
    let mut net = Network::chain(3);
    let b0 = small_msg(0, 0);
    assert_eq!(
        net.send(0, 2, &b0),
        Err(LinkError::NoLink { from: 0, to: 2 })
    );
    assert_eq!(
        net.send(1, 0, &b0),
        Err(LinkError::SenderMismatch {
            from: 1,
            claimed: 0
        })
    );
    assert!(matches!(net.send(0, 1, &b0[..4]), Err(LinkError::Wire(_))));
    assert!(matches!(
        net.broadcast(5, &b0),
        Err(LinkError::AgentOutOfRange { .. })
    ));
    assert!(matches!(
        net.send(0, 7, &b0),
        Err(LinkError::AgentOutOfRange { .. })
    ));
    assert!(net.inbox(3).is_err());
    assert_eq!(net.stats().messages(), 0);
}

#[test]
fn newest_delivery_wins_between_send_and_broadcast() {
    let mut net = Network::chain(3);
    let (a, b, c) = (small_msg(1, 1), small_msg(1, 2), small_msg(1, 3));
    net.broadcast(1, &a).unwrap();
    net.send(1, 0, &b).unwrap();
    assert_eq!(net.recv(0, 1), Some(b.as_slice()));
    assert_eq!(net.recv(2, 1), Some(a.as_slice()));
    net.broadcast(1, &c).unwrap();
    assert_eq!(net.recv(0, 1), Some(c.as_slice()));
    assert_eq!(net.recv(2, 1), Some(c.as_slice()));
    net.send(1, 2, &a).unwrap();
    let got: Vec<Vec<u8>> = (0..3)
        .flat_map(|i| {
            net.inbox(i)
                .unwrap()
                .map(|d| d.bytes.to_vec())
                .collect::<Vec<_>>()
        })
        .collect();
    assert_eq!(got, vec![c.clone(), a.clone()]);
    assert_eq!(net.stats().messages(), 6);
}

#[test]
fn buffers_are_reused() {
    let mut net = Network::chain(2);
    let b = small_msg(0, 1);
    net.send(0, 1, &b).unwrap();
    let p = net.recv(1, 0).unwrap().as_ptr();
    for round in 2..10 {
        net.clear();
        net.send(0, 1, &small_msg(0, round)).unwrap();
        assert_eq!(net.recv(1, 0).unwrap().as_ptr(), p);
    }
}

#[test]
fn report_json_shape() {
    let mut s = CommStats::new();
    let b = small_msg(2, 0);
    assert_eq!(s.record(2, 5, &b).unwrap(), 3);
    assert!(s.record(2, 5, &b[1..]).is_err());
    let v: serde_json::Value = serde_json::to_value(&s).unwrap();
    for k in [
        "bits_per_parameter",
        "total_bits",
        "total_bytes",
        "parameters_sent",
        "full_precision_bits",
        "messages",
        "per_agent",
        "per_link",
    ] {
        assert!(v.get(k).is_some(), "missing {k}");
    }
    assert_eq!(v["total_bytes"], b.len() as u64);
    assert_eq!(v["messages"], 1);
    assert_eq!(v["per_link"][0]["from"], 2);
    assert_eq!(v["per_link"][0]["to"], 5);
    assert_eq!(v["per_link"][0]["bytes"], b.len() as u64);
    assert_eq!(v["per_agent"].as_array().unwrap().len(), 6);
    let back: CommReport = serde_json::from_value(v).unwrap();
    assert_eq!(back, s.report());
    // Empty statistics serialise without NaN.
    let e = serde_json::to_string(&CommStats::new()).unwrap();
    assert!(e.contains("\"bits_per_parameter\":0.0"), "{e}");
}

/// One QMACACC(1) round on a chain of 4 through bytes only, checked
/// against the consensus term computed from the quantized tensors.
#[test]
fn qmacacc_round_through_the_network() {
    let n_agents = 4;
    let eps = 1e-3f32;
    let mut net = Network::chain(n_agents);
    let params: Vec<Vec<Vec<f32>>> = (0..n_agents)
        .map(|i| lstm_tensors(i as u64, false))
        .collect();
    let q = Quantizer::new(1).unwrap();
    let mut rngs: Vec<_> = (0..n_agents).map(|i| rng(1000 + i as u64)).collect();
    let mut own: Vec<Message> = Vec::new();
    let mut buf = Vec::new();
    for i in 0..n_agents {
        let mut m = lstm_message(&params[i], 1, 0);
        m.sender = i as u32;
        for (t, x) in m.tensors.iter_mut().zip(&params[i]) {
            if let Payload::Quantized(qt) = &mut t.payload {
                q.quantize_into(x, &mut rngs[i], qt).unwrap();
            }
        }
        encode_into(&m, Coding::Entropy, &mut buf).unwrap();
        net.broadcast(i, &buf).unwrap();
        own.push(m);
    }
    let mut rx = Message::default();
    for i in 0..n_agents {
        // Receiver side: eps * sum_j w_ij (Q(x_j) - Q(x_i)), tensor 0 only.
        let mut acc = vec![0.0f32; 256 * 64];
        let mut deliveries = 0;
        for d in net.inbox(i).unwrap() {
            decode_into(d.bytes, &mut rx).unwrap();
            assert_eq!(rx, own[d.from]);
            let (Payload::Quantized(qj), Payload::Quantized(qi)) =
                (&rx.tensors[0].payload, &own[i].tensors[0].payload)
            else {
                panic!("quantized payload expected");
            };
            qj.add_scaled_to(eps * d.weight, &mut acc).unwrap();
            qi.add_scaled_to(-eps * d.weight, &mut acc).unwrap();
            deliveries += 1;
        }
        assert_eq!(deliveries, net.graph().neighbours(i).len());
        let Payload::Quantized(qi) = &own[i].tensors[0].payload else {
            unreachable!()
        };
        let xi = qi.dequantize();
        for (k, a) in acc.iter().enumerate() {
            let mut expect = 0.0f32;
            for &(j, w) in net.graph().neighbours(i) {
                let Payload::Quantized(qj) = &own[j].tensors[0].payload else {
                    unreachable!()
                };
                expect += eps * w * (qj.dequantize_level(qj.levels[k]) - xi[k]);
            }
            assert!((a - expect).abs() <= 1e-6, "agent {i} k {k}");
        }
    }
    let s = net.stats();
    assert_eq!(s.messages(), 6);
    assert_eq!(s.parameters_sent(), 6 * LSTM_PARAMS as u64);
    assert!(s.bits_per_parameter() < 1.6, "{}", s.bits_per_parameter());
    let r = s.report();
    assert!(r.fraction_of_full_precision < 0.05);
}
