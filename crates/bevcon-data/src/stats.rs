//! Dataset statistics for `bevcon data info` and the synthetic world's report: counts per
//! split, class and attribute histograms, distance and visibility histograms, the fraction of
//! boxes without lidar points, and the moving fraction.

use crate::boxes::DetectionClass;
use crate::error::Result;
use crate::index::NuScenes;
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt;

/// Upper edges of the distance bins (metres from the ego at the LIDAR_TOP key frame, xy); the
/// last bin is open.
pub const DISTANCE_BINS: [f64; 6] = [10.0, 20.0, 30.0, 40.0, 50.0, f64::INFINITY];

/// Statistics of one set of samples.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Stats {
    /// Scenes.
    pub scenes: usize,
    /// Samples.
    pub samples: usize,
    /// All annotations (any category).
    pub annotations: usize,
    /// Annotations per category name.
    pub per_category: BTreeMap<String, usize>,
    /// Per detection class.
    pub per_class: BTreeMap<String, ClassStats>,
}

/// Statistics of one detection class.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ClassStats {
    /// Boxes.
    pub count: usize,
    /// Attribute name (`""` for none) -> count.
    pub attributes: BTreeMap<String, usize>,
    /// Counts per [`DISTANCE_BINS`] bin.
    pub distance: [usize; 6],
    /// Counts per visibility bin 1..4 (index 0 = bin 1); unknown visibility not counted.
    pub visibility: [usize; 4],
    /// Boxes with `num_lidar_pts == 0`.
    pub zero_lidar: usize,
    /// Boxes whose velocity is known and faster than 0.5 m/s.
    pub moving: usize,
    /// Boxes with known velocity.
    pub with_velocity: usize,
}

impl Stats {
    /// Statistics of the given samples (indices into `nusc.samples`).
    pub fn of_samples(nusc: &NuScenes, samples: &[usize]) -> Stats {
        let mut st = Stats { samples: samples.len(), ..Stats::default() };
        let mut scenes = std::collections::HashSet::new();
        for &si in samples {
            let s = &nusc.samples[si];
            scenes.insert(s.scene);
            let ego = s.lidar.ego_pose.translation;
            for &ai in &s.annotations {
                let a = &nusc.annotations[ai];
                st.annotations += 1;
                *st.per_category.entry(nusc.category_name(a).to_string()).or_default() += 1;
                let Some(class) = a.detection else { continue };
                let c = st.per_class.entry(class.name().to_string()).or_default();
                c.count += 1;
                let attr = a.attributes.first().map(|&i| nusc.attributes[i].name.clone()).unwrap_or_default();
                *c.attributes.entry(attr).or_default() += 1;
                let d = ((a.translation[0] - ego.x).powi(2) + (a.translation[1] - ego.y).powi(2)).sqrt();
                let bin = DISTANCE_BINS.iter().position(|&e| d < e).unwrap_or(DISTANCE_BINS.len() - 1);
                c.distance[bin] += 1;
                if let Some(v) = a.visibility {
                    if (1..=4).contains(&v) {
                        c.visibility[v as usize - 1] += 1;
                    }
                }
                if a.num_lidar_pts == 0 {
                    c.zero_lidar += 1;
                }
                if a.velocity[0].is_finite() && a.velocity[1].is_finite() {
                    c.with_velocity += 1;
                    if a.velocity[0].hypot(a.velocity[1]) > 0.5 {
                        c.moving += 1;
                    }
                }
            }
        }
        st.scenes = scenes.len();
        st
    }

    /// Statistics of a split, or of the whole version with `None`.
    pub fn of_split(nusc: &NuScenes, split: Option<&str>) -> Result<Stats> {
        let samples = match split {
            Some(s) => nusc.split_samples(s)?,
            None => (0..nusc.samples.len()).collect(),
        };
        Ok(Stats::of_samples(nusc, &samples))
    }

    /// Detection-class boxes.
    pub fn detection_boxes(&self) -> usize {
        self.per_class.values().map(|c| c.count).sum()
    }
}

impl fmt::Display for Stats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = self.detection_boxes().max(1) as f64;
        writeln!(
            f,
            "{} scenes, {} samples, {} annotations ({} of detection classes, {:.1} per sample)",
            self.scenes,
            self.samples,
            self.annotations,
            self.detection_boxes(),
            self.detection_boxes() as f64 / self.samples.max(1) as f64
        )?;
        writeln!(
            f,
            "{:<22} {:>7} {:>6}  {:>29}  {:>23}  {:>6} {:>6}",
            "class", "boxes", "share", "distance <10/20/30/40/50/+ m", "visibility 1/2/3/4 (%)", "0 pts", "moving"
        )?;
        for class in DetectionClass::ALL {
            let Some(c) = self.per_class.get(class.name()) else {
                writeln!(f, "{:<22} {:>7}", class.name(), 0)?;
                continue;
            };
            let pct = |x: usize, of: usize| 100.0 * x as f64 / of.max(1) as f64;
            let dist: Vec<String> = c.distance.iter().map(|&x| format!("{:.0}", pct(x, c.count))).collect();
            let vis_total: usize = c.visibility.iter().sum();
            let vis: Vec<String> = c.visibility.iter().map(|&x| format!("{:.0}", pct(x, vis_total))).collect();
            writeln!(
                f,
                "{:<22} {:>7} {:>5.1}%  {:>29}  {:>23}  {:>5.1}% {:>5.1}%",
                class.name(),
                c.count,
                100.0 * c.count as f64 / n,
                dist.join("/"),
                vis.join("/"),
                pct(c.zero_lidar, c.count),
                pct(c.moving, c.with_velocity)
            )?;
        }
        writeln!(f, "attributes:")?;
        for class in DetectionClass::ALL {
            if let Some(c) = self.per_class.get(class.name()) {
                let a: Vec<String> = c
                    .attributes
                    .iter()
                    .map(|(k, v)| format!("{}={v}", if k.is_empty() { "(none)" } else { k }))
                    .collect();
                writeln!(f, "  {:<20} {}", class.name(), a.join(", "))?;
            }
        }
        let others: Vec<String> = self
            .per_category
            .iter()
            .filter(|(k, _)| DetectionClass::from_category(k).is_none())
            .map(|(k, v)| format!("{k}={v}"))
            .collect();
        if !others.is_empty() {
            writeln!(f, "other categories: {}", others.join(", "))?;
        }
        Ok(())
    }
}
