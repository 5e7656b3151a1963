//! Traffic measures of an evaluated episode: the per-second samples of
//! the subscribed lanes and SUMO's trip information.

use serde::Serialize;

use super::AtscError;
use super::programs::OBS_DIM;
use super::traci::{SubId, Subscription};

/// Traffic measures of one episode (recorded when
/// [`AtscEnv::set_record_metrics`] is on), as the reference evaluates.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeMetrics {
    /// Simulated seconds sampled.
    pub seconds: usize,
    /// Mean over seconds of the mean halting vehicles per controlled-lane
    /// entry (the 300 entries of the 25 intersections, whole lanes).
    pub avg_queue: f64,
    /// Mean over seconds of the vehicles' mean waiting time [s].
    pub avg_wait_s: f64,
    /// Vehicles that arrived (trip information).
    pub arrived: usize,
    /// Mean trip duration of the arrived vehicles [s].
    pub avg_trip_duration_s: f64,
    /// Mean trip time loss (delay against free flow) [s].
    pub avg_trip_delay_s: f64,
    /// Mean trip waiting time [s].
    pub avg_trip_wait_s: f64,
}

/// Metric subscriptions and accumulators of a recorded episode.
pub(crate) struct Recorder {
    /// Position of each detector's lane in the `all_lanes` subscription.
    det_lane: Vec<usize>,
    /// Every lane's halting number, waiting time and vehicle number.
    pub(crate) all_lanes: SubId,
    seconds: usize,
    queue_sum: f64,
    wait_sum: f64,
}

impl Recorder {
    pub(crate) fn new(det_lane: Vec<usize>, all_lanes: SubId) -> Self {
        Self {
            det_lane,
            all_lanes,
            seconds: 0,
            queue_sum: 0.0,
            wait_sum: 0.0,
        }
    }

    /// Add one simulated second: `all` is the `all_lanes` subscription,
    /// `entries` each agent's controlled lanes as detector indices.
    pub(crate) fn sample(&mut self, all: &Subscription, entries: &[[usize; OBS_DIM]]) {
        let mut q = 0.0;
        for e in entries {
            q += e.iter().map(|&d| all.get(self.det_lane[d], 0)).sum::<f64>();
        }
        self.queue_sum += q / (entries.len() * OBS_DIM) as f64;
        let (mut w, mut n) = (0.0, 0.0);
        for o in 0..all.len() {
            w += all.get(o, 1);
            n += all.get(o, 2);
        }
        self.wait_sum += if n > 0.0 { w / n } else { 0.0 };
        self.seconds += 1;
    }

    /// The episode's measures, with SUMO's trip information `trips`.
    pub(crate) fn finish(&self, trips: &[Trip]) -> EpisodeMetrics {
        let n = trips.len();
        let mean = |f: fn(&Trip) -> f64| {
            if n == 0 {
                0.0
            } else {
                trips.iter().map(f).sum::<f64>() / n as f64
            }
        };
        let secs = self.seconds.max(1) as f64;
        EpisodeMetrics {
            seconds: self.seconds,
            avg_queue: self.queue_sum / secs,
            avg_wait_s: self.wait_sum / secs,
            arrived: n,
            avg_trip_duration_s: mean(|t| t.duration),
            avg_trip_delay_s: mean(|t| t.time_loss),
            avg_trip_wait_s: mean(|t| t.waiting),
        }
    }
}

/// One arrived vehicle of SUMO's trip information.
#[derive(Debug, Clone, PartialEq)]
pub struct Trip {
    pub duration: f64,
    pub time_loss: f64,
    pub waiting: f64,
}

/// Read the `<tripinfo .../>` elements of a `--tripinfo-output` file.
pub fn parse_tripinfo(text: &str) -> Result<Vec<Trip>, AtscError> {
    let mut out = Vec::new();
    let mut rest = text;
    while let Some(p) = rest.find("<tripinfo ") {
        rest = &rest[p + 10..];
        let end = rest.find('>').ok_or_else(|| {
            AtscError::Tool("SUMO's trip information ends inside a <tripinfo> element".into())
        })?;
        let elem = &rest[..end];
        let attr = |name: &str| -> Result<f64, AtscError> {
            let key = format!(" {name}=\"");
            let s = format!(" {elem}");
            let v = s
                .find(&key)
                .and_then(|i| s[i + key.len()..].split('"').next().map(str::to_owned))
                .ok_or_else(|| AtscError::Tool(format!("a <tripinfo> lacks `{name}`")))?;
            v.parse::<f64>().map_err(|_| {
                AtscError::Tool(format!("<tripinfo> `{name}`=\"{v}\" is not a number"))
            })
        };
        out.push(Trip {
            duration: attr("duration")?,
            time_loss: attr("timeLoss")?,
            waiting: attr("waitingTime")?,
        });
        rest = &rest[end..];
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tripinfo_attributes() {
        let x = r#"<tripinfos>
    <tripinfo id="f0_0.0" depart="3.00" departLane="np12_nt24_0" arrival="120.00" duration="117.00" routeLength="1034.40" waitingTime="12.00" waitingCount="2" stopTime="0.00" timeLoss="24.57" rerouteNo="0" devices="tripinfo_f0_0.0" vType="type1" speedFactor="1.02" vaporized=""/>
    <tripinfo id="f0_1.0" depart="5.00" duration="100.00" waitingTime="0.00" timeLoss="3.50"/>
</tripinfos>"#;
        let t = parse_tripinfo(x).unwrap();
        assert_eq!(t.len(), 2);
        assert_eq!(
            t[0],
            Trip {
                duration: 117.0,
                time_loss: 24.57,
                waiting: 12.0
            }
        );
        assert_eq!(t[1].time_loss, 3.5);
        assert!(parse_tripinfo("<tripinfo id=\"x\" duration=\"1\"/>").is_err());
    }
}
