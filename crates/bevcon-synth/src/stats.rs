//! Statistics of a generated dataset's annotations (printed by `bevcon data synth`).

use crate::catalog::Kind;
use bevcon_data::boxes::DetectionClass;
use std::collections::BTreeMap;
use std::fmt;

/// What the statistics need of one annotation.
#[derive(Debug, Clone)]
pub struct AnnStat {
    /// Object kind (category).
    pub kind: Kind,
    /// xy distance to the lidar at the key frame.
    pub dist: f64,
    /// Visibility token.
    pub visibility: &'static str,
    /// Lidar points in the box.
    pub num_lidar_pts: i64,
    /// Attribute name.
    pub attribute: Option<&'static str>,
    /// Ground-truth speed (m/s).
    pub speed: f64,
}

/// Summary statistics.
#[derive(Debug, Clone, Default)]
pub struct Stats {
    /// Key frames.
    pub samples: usize,
    /// Annotations.
    pub annotations: usize,
    /// Annotations per category name.
    pub per_category: BTreeMap<String, usize>,
    /// Annotations per detection class (devkit order).
    pub per_class: Vec<(String, usize)>,
    /// Annotations per attribute name.
    pub per_attribute: BTreeMap<String, usize>,
    /// Distance histogram, 10 m bins (last bin: >= 60 m).
    pub distance_hist: [usize; 7],
    /// Visibility tokens "1".."4".
    pub visibility_hist: [usize; 4],
    /// Fraction of detection-class boxes with zero lidar points.
    pub zero_lidar_fraction: f64,
    /// Fraction of vehicle / cycle / pedestrian boxes moving faster than 0.5 m/s.
    pub moving_fraction: f64,
}

impl Stats {
    /// Collects the statistics.
    pub fn from_annotations<'a>(anns: impl Iterator<Item = &'a AnnStat>, samples: usize) -> Stats {
        let mut s = Stats { samples, ..Default::default() };
        let mut cls = [0usize; 10];
        let (mut det, mut zero, mut mov_n, mut mov) = (0usize, 0usize, 0usize, 0usize);
        for a in anns {
            s.annotations += 1;
            *s.per_category.entry(a.kind.category().to_string()).or_default() += 1;
            if let Some(at) = a.attribute {
                *s.per_attribute.entry(at.to_string()).or_default() += 1;
            }
            if let Some(c) = a.kind.class() {
                cls[c.index()] += 1;
                det += 1;
                if a.num_lidar_pts == 0 {
                    zero += 1;
                }
            }
            s.distance_hist[((a.dist / 10.0) as usize).min(6)] += 1;
            let v: usize = a.visibility.parse::<usize>().unwrap_or(1).clamp(1, 4);
            s.visibility_hist[v - 1] += 1;
            if a.kind.is_vehicle() || a.kind.is_cycle() || a.kind.is_pedestrian() {
                mov_n += 1;
                if a.speed > 0.5 {
                    mov += 1;
                }
            }
        }
        s.per_class = DetectionClass::ALL.iter().map(|c| (c.name().to_string(), cls[c.index()])).collect();
        s.zero_lidar_fraction = if det > 0 { zero as f64 / det as f64 } else { 0.0 };
        s.moving_fraction = if mov_n > 0 { mov as f64 / mov_n as f64 } else { 0.0 };
        s
    }
}

impl fmt::Display for Stats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = self.annotations.max(1) as f64;
        writeln!(f, "samples {}  annotations {}  ({:.1} per sample)", self.samples, self.annotations, self.annotations as f64 / self.samples.max(1) as f64)?;
        writeln!(f, "per detection class:")?;
        for (c, k) in &self.per_class {
            writeln!(f, "  {c:<22} {k:>8}  {:5.1}%", 100.0 * *k as f64 / n)?;
        }
        writeln!(f, "other categories:")?;
        for (c, k) in &self.per_category {
            if DetectionClass::from_category(c).is_none() {
                writeln!(f, "  {c:<34} {k:>8}  {:5.1}%", 100.0 * *k as f64 / n)?;
            }
        }
        writeln!(f, "attributes:")?;
        for (a, k) in &self.per_attribute {
            writeln!(f, "  {a:<30} {k:>8}")?;
        }
        write!(f, "distance (10 m bins, last >= 60 m):")?;
        for k in self.distance_hist {
            write!(f, " {:4.1}%", 100.0 * k as f64 / n)?;
        }
        writeln!(f)?;
        write!(f, "visibility 1..4:")?;
        for k in self.visibility_hist {
            write!(f, " {:4.1}%", 100.0 * k as f64 / n)?;
        }
        writeln!(f)?;
        writeln!(f, "zero lidar points (detection classes): {:.1}%", 100.0 * self.zero_lidar_fraction)?;
        write!(f, "moving (> 0.5 m/s) among vehicles, cycles, pedestrians: {:.1}%", 100.0 * self.moving_fraction)
    }
}
