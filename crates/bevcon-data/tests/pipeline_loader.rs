//! The loader: shapes and metadata, determinism across thread counts, resume, shuffling,
//! normalisation, test mode, and clear errors for missing or corrupt images.

use bevcon_data::pipeline::image::{read_camera_image, warp_normalized};
use bevcon_data::pipeline::*;
use bevcon_data::testkit::TinyWorld;
use bevcon_data::NuScenes;
use std::collections::HashSet;
use std::sync::Arc;

fn world(dir: &std::path::Path) -> Arc<NuScenes> {
    TinyWorld { sensor_files: true, image_size: (400, 225), ..Default::default() }.write(dir, "v1.0-mini").unwrap();
    Arc::new(NuScenes::open(dir, "v1.0-mini").unwrap())
}

fn small(pair: bool) -> PipelineConfig {
    let mut c = PipelineConfig { pair, ..Default::default() };
    c.image.final_size = [176, 64];
    c
}

fn loader(nusc: &Arc<NuScenes>, pipeline: PipelineConfig, threads: usize, seed: u64) -> Loader {
    let cfg = LoaderConfig { batch_size: 2, threads, seed, ..Default::default() };
    Loader::new(Arc::clone(nusc), (0..nusc.samples.len()).collect(), pipeline, cfg).unwrap()
}

/// The error of batch (0, 0), without printing a whole batch when there is none.
fn batch_error(l: &Loader) -> String {
    match l.batch(0, 0) {
        Ok(_) => panic!("expected an error, got a batch"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn batches_have_documented_shapes_and_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let nusc = world(dir.path());
    let l = loader(&nusc, small(true), 2, 0);
    assert_eq!(l.steps_per_epoch(), 3);
    let b = l.batch(0, 0).unwrap();
    assert_eq!((b.epoch, b.step), (0, 0));
    assert_eq!(b.views.len(), 2);
    for v in &b.views {
        assert_eq!(v.images.shape, [2, 6, 3, 64, 176]);
        assert_eq!(v.images.data.len(), 2 * 6 * 3 * 64 * 176);
        assert_eq!(v.rigs.len(), 2);
        assert_eq!(v.rigs[0].cameras.len(), 6);
        assert_eq!(v.boxes_2d[0].len(), 6);
        // Four boxes per sample: five of detection classes (the rack and the animal are not),
        // less the parked car with no lidar or radar point (dropped by default).
        assert!(v.boxes.iter().all(|bs| bs.len() == 4));
        assert!(v.boxes.iter().flatten().all(|b| b.num_lidar_pts + b.num_radar_pts > 0));
        assert!(v.images.data.iter().all(|x| x.is_finite()));
    }
    for (m, &i) in b.samples.iter().zip(&l.epoch_order(0)[..2]) {
        assert_eq!(m.index, i);
        assert_eq!(m.token, nusc.samples[i].token);
        assert_eq!(m.camera_tokens.len(), 6);
        assert_eq!(m.lidar_token, nusc.samples[i].lidar.token);
        let s = &nusc.samples[i];
        match s.prev {
            None => assert!(m.ego_motion.is_none() && m.prev_sample.is_none()),
            Some(_) => {
                // The ego drives +x at 5 m/s; samples are 0.5 s apart: the previous BEV origin
                // is 2.5 m behind.
                let e = m.ego_motion.unwrap();
                assert!((e.translation - glam::DVec3::new(-2.5, 0.0, 0.0)).length() < 1e-9, "{e:?}");
                assert_eq!(m.prev_timestamp, Some(s.timestamp - 500_000));
            }
        }
    }
}

#[test]
fn empty_boxes_are_kept_when_asked() {
    let dir = tempfile::tempdir().unwrap();
    let nusc = world(dir.path());
    let mut cfg = small(false);
    cfg.gt.drop_empty = false;
    let b = loader(&nusc, cfg, 1, 0).batch(0, 0).unwrap();
    assert!(b.views[0].boxes.iter().all(|bs| bs.len() == 5));
    assert!(b.views[0].boxes.iter().flatten().any(|b| b.num_lidar_pts == 0));
    // Classes, attributes and instances come through.
    let first = &b.views[0].boxes[0];
    assert!(first.iter().any(|g| g.class == bevcon_data::boxes::DetectionClass::Pedestrian
        && g.attribute.map(|a| bevcon_data::boxes::ATTRIBUTE_NAMES[a]) == Some("pedestrian.moving")));
    assert!(first.iter().any(|g| g.class == bevcon_data::boxes::DetectionClass::Barrier && g.attribute.is_none()));
    for g in first {
        assert_eq!(nusc.annotations[g.annotation].instance, g.instance);
    }
}

#[test]
fn same_seed_gives_the_same_batches_whatever_the_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    let nusc = world(dir.path());
    let one: Vec<Batch> = loader(&nusc, small(true), 1, 9).epoch(3).collect::<Result<_, _>>().unwrap();
    let two: Vec<Batch> = loader(&nusc, small(true), 2, 9).epoch(3).collect::<Result<_, _>>().unwrap();
    let four: Vec<Batch> = loader(&nusc, small(true), 4, 9).epoch(3).collect::<Result<_, _>>().unwrap();
    assert_eq!(one.len(), 3);
    assert!(one == two && two == four, "batches differ between thread counts");
    // Another seed changes the augmentation.
    let other = loader(&nusc, small(true), 2, 10).batch(3, 0).unwrap();
    assert_ne!(other.views[0].rigs, one[0].views[0].rigs);
}

#[test]
fn resuming_at_epoch_and_step_equals_continuing() {
    let dir = tempfile::tempdir().unwrap();
    let nusc = world(dir.path());
    let l = loader(&nusc, small(false), 2, 5);
    let full: Vec<Batch> = l.epoch(1).collect::<Result<_, _>>().unwrap();
    let resumed: Vec<Batch> = loader(&nusc, small(false), 2, 5).iter_from(1, 1).collect::<Result<_, _>>().unwrap();
    assert_eq!(resumed.len(), 2);
    assert!(full[1..] == resumed[..]);
    assert_eq!(resumed[0].step, 1);
    // Recycled buffers (fully overwritten) give the same batches.
    for b in full.clone() {
        l.recycle(b);
    }
    let again: Vec<Batch> = l.epoch(1).collect::<Result<_, _>>().unwrap();
    assert!(again == full, "recycled buffers changed a batch");
    // A dropped iterator stops cleanly; a step past the epoch is an error.
    drop(l.epoch(0));
    assert!(l.batch(1, 3).is_err());
}

#[test]
fn each_epoch_visits_every_sample_once_in_a_seeded_order() {
    let dir = tempfile::tempdir().unwrap();
    let nusc = world(dir.path());
    let l = loader(&nusc, small(false), 1, 0);
    let n = nusc.samples.len();
    let orders: Vec<Vec<usize>> = (0..4).map(|e| l.epoch_order(e)).collect();
    for o in &orders {
        assert_eq!(o.iter().copied().collect::<HashSet<_>>().len(), n);
    }
    assert!(orders.windows(2).any(|w| w[0] != w[1]), "shuffle never changed the order");
    assert_eq!(orders[2], loader(&nusc, small(false), 2, 0).epoch_order(2));
    let batches: Vec<Batch> = l.epoch(2).collect::<Result<_, _>>().unwrap();
    let seen: Vec<usize> = batches.iter().flat_map(|b| b.samples.iter().map(|m| m.index)).collect();
    assert_eq!(seen, orders[2]);
    let unshuffled = Loader::new(
        Arc::clone(&nusc),
        vec![4, 1, 3],
        small(false),
        LoaderConfig { shuffle: false, batch_size: 2, drop_last: true, ..Default::default() },
    )
    .unwrap();
    assert_eq!(unshuffled.epoch_order(7), vec![4, 1, 3]);
    assert_eq!(unshuffled.steps_per_epoch(), 1);
}

#[test]
fn test_mode_batches_are_normalised_deterministic_resizes() {
    let dir = tempfile::tempdir().unwrap();
    let nusc = world(dir.path());
    let cfg = small(false).test_mode();
    let a = loader(&nusc, cfg.clone(), 2, 1).batch(0, 0).unwrap();
    let b = loader(&nusc, cfg.clone(), 2, 2).batch(0, 0).unwrap();
    let sa: Vec<usize> = a.samples.iter().map(|m| m.index).collect();
    let sb: Vec<usize> = b.samples.iter().map(|m| m.index).collect();
    if sa == sb {
        assert_eq!(a, b, "test mode must not depend on the seed");
    }
    let v = &a.views[0];
    for rig in &v.rigs {
        assert_eq!(rig.bev_aug, BevAug::IDENTITY);
        for c in &rig.cameras {
            assert!(!c.img_aug_params.flip && c.img_aug_params.rotate_deg == 0.0);
            assert_eq!(c.img_aug_params.resize, 176.0 / 400.0);
        }
    }
    // The batch is exactly the warp of the decoded image, normalised with mean/std.
    let i = a.samples[0].index;
    let cam = &nusc.samples[i].cameras[4];
    let img = read_camera_image(&nusc.path(&cam.frame.filename), "t", None).unwrap();
    let mut want = vec![0f32; 3 * 64 * 176];
    let c = &v.rigs[0].cameras[4];
    warp_normalized(&img, &c.img_aug, c.image_size, &ColorAffine::IDENTITY, &NormalizeConfig::identity(), &mut want).unwrap();
    let got = v.images.image(0, 4);
    let n = NormalizeConfig::default();
    for (k, (g, w)) in got.iter().zip(&want).enumerate() {
        let ch = k / (64 * 176);
        let expect = (w - n.mean[ch]) / n.std[ch];
        assert!((g - expect).abs() < 1e-4, "value {k}: {g} vs {expect}");
    }
}

#[test]
fn missing_image_names_the_file_and_sample_data_token() {
    let dir = tempfile::tempdir().unwrap();
    let nusc = world(dir.path());
    let cam = &nusc.samples[2].cameras[3];
    std::fs::remove_file(nusc.path(&cam.frame.filename)).unwrap();
    let l = Loader::new(Arc::clone(&nusc), vec![2], small(false), LoaderConfig::default()).unwrap();
    let e = batch_error(&l);
    assert!(e.contains(&cam.frame.filename), "{e}");
    assert!(e.contains(&cam.frame.token.to_string()), "{e}");
    // Through the prefetching iterator too, and the iterator ends after the error.
    let mut it = l.epoch(0);
    assert!(it.next().unwrap().is_err());
    assert!(it.next().is_none());
}

#[test]
fn corrupt_jpeg_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let nusc = world(dir.path());
    let cam = &nusc.samples[0].cameras[0];
    let path = nusc.path(&cam.frame.filename);
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 3]).unwrap();
    let l = Loader::new(Arc::clone(&nusc), vec![0], small(false), LoaderConfig::default()).unwrap();
    let e = batch_error(&l);
    assert!(e.contains("corrupt JPEG") && e.contains(&cam.frame.filename) && e.contains(&cam.frame.token.to_string()), "{e}");
    std::fs::write(&path, b"not a jpeg at all").unwrap();
    let e = batch_error(&l);
    assert!(e.contains("corrupt JPEG"), "{e}");
}

#[test]
fn bad_loader_arguments_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let nusc = world(dir.path());
    let e = Loader::new(Arc::clone(&nusc), vec![0, 99], small(false), LoaderConfig::default()).err().unwrap();
    assert!(e.to_string().contains("99"), "{e}");
    let e = Loader::new(Arc::clone(&nusc), vec![0], small(false), LoaderConfig { batch_size: 0, ..Default::default() }).err().unwrap();
    assert!(e.to_string().contains("batch_size"), "{e}");
}
