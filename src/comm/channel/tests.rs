use super::*;
use crate::config::Config;

fn cfg() -> ChannelConfig {
    ChannelConfig::default()
}

fn chain(n: usize, c: &ChannelConfig, seed: u64) -> Channel {
    Channel::new(c, &CommGraph::chain(n), seed, Flow::States, 0.1).unwrap()
}

fn triples(d: &[Delivery]) -> Vec<(usize, usize, u64, u64)> {
    d.iter().map(|d| (d.from, d.to, d.id.seq, d.age)).collect()
}

#[test]
fn perfect_channel_delivers_everything_in_its_tick() {
    let mut ch = chain(3, &cfg(), 1);
    assert!(ch.is_perfect());
    // Sent in any order, delivered sorted by receiver, sender, message.
    ch.send(0, 2, 1, 10).unwrap();
    ch.broadcast(0, 1, 20).unwrap();
    ch.send(0, 0, 1, 3000).unwrap();
    let d = triples(ch.deliver(0).unwrap());
    assert_eq!(
        d,
        vec![(1, 0, 0, 0), (0, 1, 0, 0), (2, 1, 0, 0), (1, 2, 0, 0)]
    );
    assert_eq!(ch.latest(1, 0).map(|r| r.id.seq), Some(0));
    assert_eq!(ch.latest_slot(1, 1).map(|r| r.id.from), Some(2));
    assert_eq!(ch.latest(0, 2), None, "no link 2 -> 0");
    // Nothing new in tick 1: the held messages age.
    assert!(ch.deliver(1).unwrap().is_empty());
    assert_eq!(ch.latest(2, 1).map(|r| r.age), Some(1));
    let r = ch.report();
    assert_eq!(r.ticks, 2);
    let l = |from, to| {
        r.per_link
            .iter()
            .find(|l| (l.from, l.to) == (from, to))
            .unwrap()
    };
    // 3000 bytes in packets of 1452 payload bytes: 1452 + 1452 + 96.
    assert_eq!(
        (l(0, 1).packets_sent, l(0, 1).bytes_on_air),
        (3, 3000 + 3 * 48)
    );
    assert_eq!((l(1, 0).packets_sent, l(1, 0).bytes_on_air), (1, 68));
    assert_eq!(l(1, 0).age.counts, vec![1]);
    // The broadcast went on air once.
    assert_eq!(r.per_agent[1].bytes_on_air, 68);
    assert_eq!(r.per_agent[1].transmissions, 1);
    assert!(
        r.per_link
            .iter()
            .all(|l| l.messages_lost == 0 && l.messages_late == 0)
    );
}

#[test]
fn a_message_of_a_later_tick_waits_for_its_tick() {
    for c in [
        cfg(),
        ChannelConfig {
            delay_steps: 0,
            jitter_steps: 0,
            loss: Loss::Independent { p: 0.0 },
            medium: Medium::Queue,
            ..cfg()
        },
    ] {
        let mut ch = chain(2, &c, 0);
        ch.send(5, 0, 1, 20).unwrap();
        ch.send(3, 0, 1, 20).unwrap();
        assert_eq!(triples(ch.deliver(3).unwrap()), vec![(0, 1, 1, 0)], "{c:?}");
        assert!(ch.deliver(4).unwrap().is_empty());
        assert_eq!(triples(ch.deliver(6).unwrap()), vec![(0, 1, 0, 1)]);
        // Ticks 3 to 6.
        assert_eq!(ch.report().ticks, 4);
    }
}

#[test]
fn packets_and_header_bytes_by_hand() {
    let c = ChannelConfig {
        mtu_bytes: 100,
        ..cfg()
    };
    let ch = chain(2, &c, 0);
    // 100 - 48 = 52 payload bytes per packet.
    for (len, packets, on_air) in [
        (0, 1, 48),
        (1, 1, 49),
        (52, 1, 100),
        (53, 2, 149),
        (104, 2, 200),
    ] {
        assert_eq!(ch.packets(len), packets, "{len}");
        assert_eq!(ch.bytes_on_air(len), on_air, "{len}");
    }
    assert_eq!(PACKET_HEADER_BYTES, 48);
}

#[test]
fn errors_say_what_is_wrong() {
    let mut ch = chain(3, &cfg(), 0);
    assert_eq!(
        ch.send(0, 0, 2, 1),
        Err(ChannelError::NoLink { from: 0, to: 2 })
    );
    assert!(matches!(
        ch.broadcast(0, 3, 1),
        Err(ChannelError::AgentOutOfRange {
            agent: 3,
            n_agents: 3
        })
    ));
    ch.deliver(4).unwrap();
    let e = ch.send(4, 0, 1, 1).unwrap_err();
    assert_eq!(
        e,
        ChannelError::TickClosed {
            tick: 4,
            delivered: 4
        }
    );
    assert!(e.to_string().contains("before delivering"), "{e}");
    assert!(ch.deliver(3).is_err());
    let e = Channel::new(&cfg(), &CommGraph::chain(2), 0, Flow::States, 0.0).unwrap_err();
    assert!(e.to_string().contains("> 0"), "{e}");
    let tiny = ChannelConfig {
        rate_bps: 1000.0,
        medium: Medium::Queue,
        ..cfg()
    };
    let e = Channel::new(&tiny, &CommGraph::chain(2), 0, Flow::States, 0.1).unwrap_err();
    let text = e.to_string();
    assert!(
        text.contains("100 bits") && text.contains("12000 bits"),
        "{text}"
    );
}

/// `n` single-packet messages over link 0 -> 1, one per tick; which ticks' arrived.
fn arrivals(c: &ChannelConfig, seed: u64, n: u64) -> Vec<bool> {
    let mut ch = chain(2, c, seed);
    let mut got = vec![false; n as usize];
    for t in 0..n {
        ch.send(t, 0, 1, 20).unwrap();
        for d in ch.deliver(t).unwrap() {
            got[d.sent as usize] = true;
        }
    }
    got
}

#[test]
fn independent_loss_is_within_binomial_bounds() {
    let p = 0.3;
    let c = ChannelConfig {
        loss: Loss::Independent { p },
        ..cfg()
    };
    let n = 20_000u64;
    let lost = arrivals(&c, 7, n).iter().filter(|&&a| !a).count() as f64;
    let (mean, sd) = (n as f64 * p, (n as f64 * p * (1.0 - p)).sqrt());
    assert!(
        (lost - mean).abs() < 5.0 * sd,
        "{lost} lost, expected {mean} +- {sd}"
    );
    // Other seeds, other patterns, the same law.
    assert_ne!(arrivals(&c, 7, 200), arrivals(&c, 8, 200));

    // A message of k packets is lost when any packet is: 1 - (1-p)^3.
    let c = ChannelConfig {
        loss: Loss::Independent { p: 0.1 },
        ..cfg()
    };
    let mut ch = chain(2, &c, 3);
    let m = 10_000u64;
    for t in 0..m {
        ch.send(t, 0, 1, 3 * 1452).unwrap();
        ch.deliver(t).unwrap();
    }
    let l = &ch.report().per_link[0];
    assert_eq!(l.packets_sent, 3 * m);
    assert_eq!(l.messages_lost + l.messages_delivered, m);
    let q = 1.0 - 0.9f64.powi(3);
    let sd = (m as f64 * q * (1.0 - q)).sqrt();
    assert!(
        (l.messages_lost as f64 - m as f64 * q).abs() < 5.0 * sd,
        "{l:?}"
    );
    let sdp = (3.0 * m as f64 * 0.09).sqrt();
    assert!(
        (l.packets_lost as f64 - 0.3 * m as f64).abs() < 5.0 * sdp,
        "{l:?}"
    );
}

#[test]
fn gilbert_elliott_matches_its_stationary_loss_and_burst_length() {
    let (g2b, b2g, lg, lb) = (0.05, 0.25, 0.01, 0.8);
    let loss = Loss::GilbertElliott {
        p_good_to_bad: g2b,
        p_bad_to_good: b2g,
        loss_good: lg,
        loss_bad: lb,
    };
    // pi_bad = 0.05 / 0.3 = 1/6; loss = 5/6 * 0.01 + 1/6 * 0.8.
    let expect = 5.0 / 6.0 * 0.01 + 0.8 / 6.0;
    assert!((loss.stationary_loss() - expect).abs() < 1e-15);
    let n = 200_000u64;
    let c = ChannelConfig { loss, ..cfg() };
    let lost = arrivals(&c, 11, n).iter().filter(|&&a| !a).count() as f64 / n as f64;
    // Variance of the mean: the state chain's part (lambda = 1 - g2b - b2g
    // its second eigenvalue) plus the independent draws given the states.
    let pb = 1.0 / 6.0;
    let lambda = 1.0 - g2b - b2g;
    let chain_var = pb * (1.0 - pb) * (lb - lg) * (lb - lg) * (1.0 + lambda) / (1.0 - lambda);
    let draw_var = (1.0 - pb) * lg * (1.0 - lg) + pb * lb * (1.0 - lb);
    let sd = ((chain_var + draw_var) / n as f64).sqrt();
    assert!(
        (lost - expect).abs() < 5.0 * sd,
        "{lost} against {expect} +- {sd}"
    );

    // Gilbert's case (the good state loses nothing, the bad one all):
    // a burst is a stay in the bad state, geometric with mean 1 / b2g.
    let c = ChannelConfig {
        loss: Loss::GilbertElliott {
            p_good_to_bad: g2b,
            p_bad_to_good: b2g,
            loss_good: 0.0,
            loss_bad: 1.0,
        },
        ..cfg()
    };
    let got = arrivals(&c, 12, n);
    let mut bursts = Vec::new();
    let mut run = 0u64;
    for &a in &got {
        if a {
            if run > 0 {
                bursts.push(run);
            }
            run = 0;
        } else {
            run += 1;
        }
    }
    let mean = bursts.iter().sum::<u64>() as f64 / bursts.len() as f64;
    // Geometric: variance (1 - b2g) / b2g^2 = 12.
    let sd = (12.0 / bursts.len() as f64).sqrt();
    assert!(
        (mean - 4.0).abs() < 5.0 * sd,
        "mean burst {mean} over {} bursts",
        bursts.len()
    );
    let rate = got.iter().filter(|&&a| !a).count() as f64 / n as f64;
    let sd = (pb * (1.0 - pb) * (1.0 + lambda) / (1.0 - lambda) / n as f64).sqrt();
    assert!((rate - pb).abs() < 5.0 * sd, "{rate}");
    // A chain that cannot enter its bad state loses nothing.
    let never = Loss::GilbertElliott {
        p_good_to_bad: 0.0,
        p_bad_to_good: 0.5,
        loss_good: 0.0,
        loss_bad: 1.0,
    };
    assert!(never.is_lossless());
}

#[test]
fn fixed_delay_and_the_stale_policies() {
    let c = ChannelConfig {
        delay_steps: 2,
        max_age_steps: 1,
        ..cfg()
    };
    let mut ch = chain(2, &c, 0);
    assert!(!ch.is_perfect());
    ch.send(0, 0, 1, 20).unwrap();
    assert!(ch.deliver(0).unwrap().is_empty());
    assert!(ch.deliver(1).unwrap().is_empty());
    assert_eq!(ch.in_flight(), 1);
    assert_eq!(triples(ch.deliver(2).unwrap()), vec![(0, 1, 0, 2)]);
    // Used with its age, and counted late (2 > max_age 1).
    assert_eq!(ch.latest(1, 0).map(|r| r.age), Some(2));
    let l = ch.report().per_link[0].clone();
    assert_eq!(
        (l.messages_late, l.messages_delivered, l.packets_late),
        (1, 1, 1)
    );
    assert_eq!(l.age.counts, vec![0, 0, 1]);

    let drop = ChannelConfig {
        stale: Stale::Drop,
        ..c.clone()
    };
    let mut ch = chain(2, &drop, 0);
    ch.send(0, 0, 1, 20).unwrap();
    assert!(ch.deliver(2).unwrap().is_empty());
    assert_eq!(ch.latest(1, 0), None);
    let l = ch.report().per_link[0].clone();
    assert_eq!(
        (
            l.messages_late,
            l.messages_dropped_stale,
            l.messages_delivered
        ),
        (1, 1, 0)
    );

    // Under "drop", a held message is returned only while it is young
    // enough: delay 1, max age 1.
    let young = ChannelConfig {
        delay_steps: 1,
        ..drop
    };
    let mut ch = chain(2, &young, 0);
    ch.send(0, 0, 1, 20).unwrap();
    ch.deliver(1).unwrap();
    assert_eq!(ch.latest(1, 0).map(|r| r.age), Some(1));
    ch.deliver(2).unwrap();
    assert_eq!(ch.latest(1, 0), None);
}

#[test]
fn jitter_is_uniform_and_older_arrivals_are_obsolete() {
    let c = ChannelConfig {
        delay_steps: 1,
        jitter_steps: 3,
        max_age_steps: 10,
        ..cfg()
    };
    let mut ch = chain(2, &c, 5);
    assert_eq!(ch.max_flight_ticks(), 4);
    let n = 8000u64;
    let mut newest = 0;
    for t in 0..n + 4 {
        if t < n {
            ch.send(t, 0, 1, 20).unwrap();
        }
        for d in ch.deliver(t).unwrap() {
            assert!((1..=4).contains(&d.age), "{d:?}");
            // The receiver only ever moves forward.
            assert!(d.id.seq >= newest);
            newest = d.id.seq;
        }
    }
    let l = ch.report().per_link[0].clone();
    assert_eq!(l.age.counts[0], 0);
    assert_eq!(l.age.messages, n);
    assert_eq!(l.messages_delivered + l.messages_obsolete, n);
    assert!(l.messages_obsolete > 0);
    let sd = (n as f64 * 0.25 * 0.75).sqrt();
    for a in 1..=4 {
        let k = l.age.counts[a] as f64;
        assert!((k - n as f64 / 4.0).abs() < 5.0 * sd, "age {a}: {k}");
    }
    assert!((l.age.mean - 2.5).abs() < 0.05, "{}", l.age.mean);
}

/// A medium that carries exactly two 100-byte packets per 0.1 s tick.
fn two_packets(medium: Medium) -> ChannelConfig {
    ChannelConfig {
        mtu_bytes: 100,
        rate_bps: 16_000.0,
        medium,
        queue_ticks: 5,
        ..cfg()
    }
}

#[test]
fn queued_packets_wait_for_airtime() {
    let mut ch = chain(2, &two_packets(Medium::Queue), 0);
    // 156 bytes: three full packets of 800 bits; two fit per tick.
    ch.send(0, 0, 1, 156).unwrap();
    assert!(ch.deliver(0).unwrap().is_empty());
    assert_eq!(ch.queued(), 1);
    assert_eq!(triples(ch.deliver(1).unwrap()), vec![(0, 1, 0, 1)]);
    let r = ch.report();
    assert_eq!(r.per_link[0].bytes_on_air, 300);
    // 2400 bits at 16 kbit/s = 0.15 s over 2 ticks of 0.1 s.
    assert!((r.per_link[0].airtime_seconds - 0.15).abs() < 1e-12);
    assert!((r.per_agent[0].airtime_share - 0.75).abs() < 1e-12);
    assert!((r.per_agent[1].busy_share - 0.75).abs() < 1e-12);
    assert!((r.per_agent[0].busiest_tick_share - 1.0).abs() < 1e-12);

    // A queue limit of 0 ticks: what is not on air in its own tick is dropped.
    let c = ChannelConfig {
        queue_ticks: 0,
        ..two_packets(Medium::Queue)
    };
    let mut ch = chain(2, &c, 0);
    ch.send(0, 0, 1, 156).unwrap();
    assert!(ch.deliver(3).unwrap().is_empty());
    let l = &ch.report().per_link[0];
    assert_eq!((l.packets_sent, l.messages_dropped_medium), (2, 1));

    // A sender's messages go in its order: the second waits for the first.
    let mut ch = chain(2, &two_packets(Medium::Queue), 0);
    ch.send(0, 0, 1, 156).unwrap();
    ch.send(0, 0, 1, 10).unwrap();
    ch.deliver(0).unwrap();
    // Tick 1: the first's last packet (800 bits), then the second (464).
    let d = triples(ch.deliver(1).unwrap());
    assert_eq!(d, vec![(0, 1, 0, 1), (0, 1, 1, 1)]);
    assert_eq!(ch.latest(1, 0).map(|r| r.id.seq), Some(1));
}

#[test]
fn dropping_medium_and_the_range_of_a_sender() {
    let mut ch = chain(2, &two_packets(Medium::Drop), 0);
    ch.send(0, 0, 1, 156).unwrap();
    ch.send(0, 0, 1, 10).unwrap();
    // The first does not fit (2 of 3 packets aired, then dropped); the
    // second's one packet does not fit either: both dropped.
    assert!(ch.deliver(0).unwrap().is_empty());
    let l = &ch.report().per_link[0];
    assert_eq!((l.packets_sent, l.messages_dropped_medium), (2, 2));
    assert_eq!(ch.queued(), 0);

    // Four vehicles, each sender reaching one position either way: 0 and 3
    // do not share a medium, so each gets both its packets on air at once.
    let ranged = ChannelConfig {
        range: Some(1),
        ..two_packets(Medium::Queue)
    };
    let mut ch = chain(4, &ranged, 0);
    ch.send(0, 0, 1, 104).unwrap();
    ch.send(0, 3, 2, 104).unwrap();
    assert_eq!(
        triples(ch.deliver(0).unwrap()),
        vec![(0, 1, 0, 0), (3, 2, 0, 0)]
    );
    let r = ch.report();
    // Vehicle 1 hears 0 (1600 bits), vehicle 2 hears 3: each tick full.
    assert_eq!(
        r.per_agent
            .iter()
            .map(|a| a.busiest_tick_share)
            .collect::<Vec<_>>(),
        vec![1.0, 1.0, 1.0, 1.0]
    );
    // One medium for all: the two messages take two ticks.
    let mut ch = chain(4, &two_packets(Medium::Queue), 0);
    ch.send(0, 0, 1, 104).unwrap();
    ch.send(0, 3, 2, 104).unwrap();
    assert_eq!(ch.deliver(0).unwrap().len(), 1);
    assert_eq!(ch.deliver(1).unwrap().len(), 1);
}

#[test]
fn consensus_round_airtime_at_dsrc_rate() {
    // 8 vehicles broadcast one full-precision consensus message each
    // (33,280 f32 = 133,120 bytes) in a round of 60 steps (6 s).
    let mut ch = Channel::new(&cfg(), &CommGraph::chain(8), 0, Flow::Consensus, 6.0).unwrap();
    let len = 133_120;
    // 91 packets of 1452 bytes and one of 988: 92 headers.
    assert_eq!(ch.packets(len), 92);
    assert_eq!(ch.bytes_on_air(len), 133_120 + 92 * 48);
    for i in 0..8 {
        ch.broadcast(0, i, len).unwrap();
    }
    ch.deliver(0).unwrap();
    let r = ch.report();
    let bits = 8.0 * 137_536.0;
    let each = bits / 6e6;
    assert!((r.per_agent[3].airtime_seconds - each).abs() < 1e-12);
    assert!((r.per_agent[3].busy_share - 8.0 * each / 6.0).abs() < 1e-12);
    // In 10 Hz steps of 0.6 Mbit the same round needs 14.7 ticks.
    let mut st = Channel::new(&cfg(), &CommGraph::chain(8), 0, Flow::States, 0.1).unwrap();
    for i in 0..8 {
        st.broadcast(0, i, len).unwrap();
    }
    st.deliver(0).unwrap();
    let share = st.report().per_agent[0].busiest_tick_share;
    assert!((share - 8.0 * bits / 600_000.0).abs() < 1e-9, "{share}");
}

/// A lossy, delayed, queued, ranged channel on a chain of 5.
fn busy() -> ChannelConfig {
    ChannelConfig {
        mtu_bytes: 200,
        loss: Loss::GilbertElliott {
            p_good_to_bad: 0.1,
            p_bad_to_good: 0.3,
            loss_good: 0.02,
            loss_bad: 0.6,
        },
        delay_steps: 1,
        jitter_steps: 2,
        max_age_steps: 2,
        rate_bps: 40_000.0,
        range: Some(2),
        medium: Medium::Queue,
        queue_ticks: 3,
        ..cfg()
    }
}

/// A run's report, every delivered `(from, to, seq)`, the final latest table.
type Outcome = (
    ChannelReport,
    Vec<(usize, usize, u64)>,
    Vec<Option<Received>>,
);

/// Run `busy()` for `ticks`, senders in the order `order(t)`, delivering
/// every `every` ticks; returns the report, every delivered message and
/// the final latest table.
fn run(seed: u64, ticks: u64, every: u64, order: impl Fn(u64) -> Vec<usize>) -> Outcome {
    let mut ch = chain(5, &busy(), seed);
    let mut got = Vec::new();
    for t in 0..ticks {
        for i in order(t) {
            ch.broadcast(t, i, 150 + 37 * i).unwrap();
            if i > 0 {
                ch.send(t, i, i - 1, 10).unwrap();
            }
        }
        if t % every == every - 1 || t == ticks - 1 {
            got.extend(
                ch.deliver(t)
                    .unwrap()
                    .iter()
                    .map(|d| (d.from, d.to, d.id.seq)),
            );
        }
    }
    got.sort_unstable();
    let latest = ch.links().iter().map(|&(f, t)| ch.latest(t, f)).collect();
    (ch.report(), got, latest)
}

#[test]
fn same_seed_same_deliveries_in_any_processing_order() {
    let forward = |_| (0..5).collect::<Vec<_>>();
    let (r, got, latest) = run(9, 300, 1, forward);
    let (packets, lost) = r.packets();
    assert!(
        packets > 0 && lost > 0 && got.len() > 100,
        "{packets} {lost}"
    );
    assert!(r.per_link.iter().any(|l| l.messages_dropped_medium > 0));
    // Senders in another order each tick.
    let shuffled = |t: u64| {
        let mut v: Vec<usize> = (0..5).collect();
        v.rotate_left((t % 5) as usize);
        v.reverse();
        v
    };
    let (r2, got2, latest2) = run(9, 300, 1, shuffled);
    assert_eq!(r2, r);
    assert_eq!(got2, got);
    assert_eq!(latest2, latest);
    // Delivering every third tick changes only when the caller learns of
    // an arrival: the same messages, the same statistics.
    let (r3, got3, _) = run(9, 300, 3, forward);
    assert_eq!(got3, got);
    assert_eq!(r3.per_link, r.per_link);
    // Another seed, another outcome.
    let (r4, _, _) = run(10, 300, 1, forward);
    assert_ne!(r4.per_link, r.per_link);
}

#[test]
fn flows_draw_from_their_own_streams() {
    let c = ChannelConfig {
        loss: Loss::Independent { p: 0.5 },
        ..cfg()
    };
    let g = CommGraph::chain(2);
    let pattern = |flow: Flow| {
        let mut ch = Channel::new(&c, &g, 3, flow, 0.1).unwrap();
        assert_eq!(ch.clock(), flow.clock());
        (0..64)
            .map(|t| {
                ch.send(t, 0, 1, 20).unwrap();
                ch.deliver(t).unwrap().len()
            })
            .collect::<Vec<_>>()
    };
    let flows = [
        Flow::States,
        Flow::StepMessages,
        Flow::Gradients,
        Flow::Consensus,
    ];
    for (k, &a) in flows.iter().enumerate() {
        assert_eq!(pattern(a), pattern(a));
        for &b in &flows[k + 1..] {
            assert_ne!(pattern(a), pattern(b), "{a:?} and {b:?}");
        }
    }
    // The two directions of a link draw apart too.
    let mut ch = Channel::new(&c, &g, 3, Flow::States, 0.1).unwrap();
    let (mut fwd, mut back) = (Vec::new(), Vec::new());
    for t in 0..64 {
        ch.send(t, 0, 1, 20).unwrap();
        ch.send(t, 1, 0, 20).unwrap();
        let d = ch.deliver(t).unwrap();
        fwd.push(d.iter().any(|d| d.to == 1));
        back.push(d.iter().any(|d| d.to == 0));
    }
    assert_ne!(fwd, back);
}

#[test]
fn a_saved_channel_continues_bit_for_bit() {
    let mut a = chain(5, &busy(), 4);
    let step = |ch: &mut Channel, t: u64| {
        for i in 0..5 {
            ch.broadcast(t, i, 300).unwrap();
        }
        triples(ch.deliver(t).unwrap())
    };
    for t in 0..50 {
        step(&mut a, t);
    }
    let mut b: Channel = serde_json::from_str(&serde_json::to_string(&a).unwrap()).unwrap();
    for t in 50..100 {
        assert_eq!(step(&mut a, t), step(&mut b, t));
    }
    assert_eq!(a.report(), b.report());
}

#[test]
fn reports_merge_and_reset() {
    let mut ch = chain(3, &busy(), 2);
    for t in 0..40 {
        ch.broadcast(t, 1, 120).unwrap();
        ch.deliver(t).unwrap();
    }
    let first = ch.report();
    ch.reset_stats();
    assert_eq!(ch.report().per_link[0].messages_sent, 0);
    for t in 40..80 {
        ch.broadcast(t, 1, 120).unwrap();
        ch.deliver(t).unwrap();
    }
    let second = ch.report();
    let m = first.merged(&second);
    assert_eq!(m.ticks, 80);
    for k in 0..m.per_link.len() {
        let (a, b, s) = (&first.per_link[k], &second.per_link[k], &m.per_link[k]);
        assert_eq!(s.messages_sent, a.messages_sent + b.messages_sent);
        assert_eq!(s.packets_lost, a.packets_lost + b.packets_lost);
        assert_eq!(s.age.sum, a.age.sum + b.age.sum);
        assert_eq!(s.age.messages, a.age.messages + b.age.messages);
        let air = a.airtime_seconds + b.airtime_seconds;
        assert!((s.airtime_share - air / 8.0).abs() < 1e-12);
    }
    let json = serde_json::to_string(&m).unwrap();
    assert!(json.contains("\"messages_dropped_medium\""), "{json}");
}

#[test]
fn config_table_defaults_round_trip_and_range_errors() {
    let c = Config::default();
    assert!(c.channel.is_default());
    assert!(
        !c.to_toml().contains("[channel"),
        "the default is not written"
    );
    let text = "[channel]\nmtu_bytes = 400\ndelay_steps = 1\nstale = \"drop\"\nmedium = \"queue\"\nrange = 2\n\
                [channel.loss]\nmodel = \"gilbert_elliott\"\np_good_to_bad = 0.1\np_bad_to_good = 0.4\nloss_good = 0.0\nloss_bad = 0.5\n";
    let c = Config::from_toml(text, "t").unwrap();
    assert_eq!(c.channel.range, Some(2));
    assert_eq!(c.channel.stale, Stale::Drop);
    assert!(matches!(
        c.channel.loss,
        Loss::GilbertElliott {
            p_bad_to_good: 0.4,
            ..
        }
    ));
    assert_eq!(Config::from_toml(&c.to_toml(), "back").unwrap(), c);
    let inline = Config::from_toml(
        "[channel]\nloss = { model = \"independent\", p = 0.1 }\n",
        "t",
    )
    .unwrap();
    assert_eq!(inline.channel.loss, Loss::Independent { p: 0.1 });

    let err = |text: &str| Config::from_toml(text, "t").unwrap_err().to_string();
    for (text, key) in [
        ("[channel]\nmtu_bytes = 48\n", "channel.mtu_bytes"),
        ("[channel]\nrate_bps = 0.0\n", "channel.rate_bps"),
        ("[channel]\nrange = 0\n", "channel.range"),
        (
            "[channel]\njitter_rounds = 2000000\n",
            "channel.jitter_rounds",
        ),
        (
            "[channel.loss]\nmodel = \"independent\"\np = 1.5\n",
            "channel.loss.p",
        ),
        (
            "[channel.loss]\nmodel = \"gilbert_elliott\"\np_good_to_bad = 0.1\np_bad_to_good = -0.1\nloss_good = 0.0\nloss_bad = 1.0\n",
            "channel.loss.p_bad_to_good",
        ),
    ] {
        let e = err(text);
        assert!(e.contains(key) && e.contains("allowed"), "{text:?} -> {e}");
    }
    // Unknown models and keys are named by the parser.
    let e = err("[channel.loss]\nmodel = \"bursty\"\n");
    assert!(e.contains("bursty") && e.contains("gilbert_elliott"), "{e}");
    let e = err("[channel.loss]\nmodel = \"independent\"\np = 0.1\nq = 0.2\n");
    assert!(e.contains('q'), "{e}");
    let e = err("[channel]\nmedium = \"csma\"\n");
    assert!(e.contains("csma") && e.contains("queue"), "{e}");
}
