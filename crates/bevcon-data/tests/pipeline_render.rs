//! Rendering a sample: a PNG of the documented size with cameras, wireframes and a BEV panel.

use bevcon_data::pipeline::render::{read_lidar_points, render_sample, render_view_plan, save_png, RenderOptions};
use bevcon_data::pipeline::*;
use bevcon_data::testkit::TinyWorld;
use bevcon_data::NuScenes;

#[test]
fn render_writes_a_png_of_three_tiles_plus_bev_panel() {
    let dir = tempfile::tempdir().unwrap();
    TinyWorld { sensor_files: true, image_size: (400, 225), ..Default::default() }.write(dir.path(), "v1.0-mini").unwrap();
    let nusc = NuScenes::open(dir.path(), "v1.0-mini").unwrap();
    let img = render_sample(&nusc, 1, &RenderOptions::default()).unwrap();
    assert_eq!((img.width(), img.height()), (3 * 400 + 450, 450));
    let out = dir.path().join("x.png");
    save_png(&img, &out).unwrap();
    let back = ::image::open(&out).unwrap();
    assert_eq!((back.width(), back.height()), (1650, 450));
    // The front camera sees the moving car: some pixels carry the car colour.
    let car = [255u8, 158, 0];
    let front = (400..800).flat_map(|x| (0..225).map(move |y| (x, y)));
    assert!(front.filter(|&(x, y)| img.get_pixel(x, y).0 == car).count() > 50, "no car wireframe in CAM_FRONT");
    // An augmented view renders at the augmented size.
    let mut cfg = PipelineConfig::default();
    cfg.image.final_size = [352, 128];
    let plan = plan_sample(&nusc, 1, &cfg, AugKey { seed: 0, epoch: 0, sample: 1 }).unwrap();
    let aug = render_view_plan(&nusc, 1, &plan.views[0], &RenderOptions::default()).unwrap();
    assert_eq!((aug.width(), aug.height()), (3 * 352 + 256, 256));
}

#[test]
fn bad_lidar_file_names_file_and_token() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x.pcd.bin");
    std::fs::write(&p, [0u8; 21]).unwrap();
    let e = read_lidar_points(&p, "abc123").unwrap_err().to_string();
    assert!(e.contains("x.pcd.bin") && e.contains("abc123") && e.contains("21 bytes"), "{e}");
    std::fs::write(&p, [0u8; 40]).unwrap();
    assert_eq!(read_lidar_points(&p, "t").unwrap().len(), 2);
    let e = save_png(&::image::RgbImage::new(2, 2), &dir.path().join("no/such/dir/x.png")).unwrap_err();
    assert!(e.to_string().contains("x.png"), "{e}");
}

/// Issue 26: predictions beside the ground truth. The PNG is read back and checked where each
/// box must be: a false positive's class colour along its projected bottom edge in CAM_FRONT,
/// the true / false positive markers at their centres in the BEV panel, the missed box's colour
/// along its footprint, and the legend's counts do not hide the boxes.
#[test]
fn overlay_draws_predictions_in_class_colour_with_tp_fp_and_miss_marks_where_the_boxes_are() {
    use bevcon_data::boxes::{BevBox, DetectionClass};
    use bevcon_data::pipeline::render::*;
    use glam::{DVec2, DVec3, DVec4};
    let dir = tempfile::tempdir().unwrap();
    TinyWorld { sensor_files: true, image_size: (400, 225), ..Default::default() }.write(dir.path(), "v1.0-mini").unwrap();
    let nusc = NuScenes::open(dir.path(), "v1.0-mini").unwrap();
    let bev = |x: f64, y: f64, wlh: [f64; 3]| BevBox { center: DVec3::new(x, y, wlh[2] / 2.0), wlh: DVec3::from_array(wlh), yaw: 0.0, velocity: DVec2::ZERO };
    let boxed = |b: BevBox, class, score: Option<f64>, mark, partner| MarkedBox { bev: b, class, score, mark, partner };
    let truck = bev(25.0, -2.0, [2.5, 8.0, 3.0]);
    let bus = bev(-20.0, 10.0, [2.9, 11.0, 3.2]);
    let cone = bev(40.0, 40.0, [0.5, 0.5, 1.0]);
    let overlay = Overlay {
        gt: vec![
            boxed(bev(12.0, 2.5, [1.9, 4.5, 1.7]), DetectionClass::Car, None, Mark::Detected, Some(0)),
            boxed(bus, DetectionClass::Bus, None, Mark::Missed, None),
            boxed(cone, DetectionClass::TrafficCone, None, Mark::Ignored, None),
        ],
        predictions: vec![
            boxed(bev(12.5, 2.5, [1.9, 4.5, 1.7]), DetectionClass::Car, Some(0.9), Mark::TruePositive, Some(0)),
            boxed(truck, DetectionClass::Truck, Some(0.45), Mark::FalsePositive, None),
        ],
        caption: "score >= 0.30, match < 2 m".into(),
    };
    let opts = RenderOptions::default();
    let img = render_overlay(&nusc, 0, &overlay, &opts).unwrap();
    let rig = identity_rig(&nusc, 0).unwrap();
    let layout = Layout::of(&rig, &opts);
    assert_eq!((img.width(), img.height()), layout.size());
    assert_eq!(layout.size(), (3 * 400 + 450, 450));
    let out = dir.path().join("overlay.png");
    save_png(&img, &out).unwrap();
    let back = ::image::open(&out).unwrap().to_rgb8();
    assert_eq!((back.width(), back.height()), (1650, 450));
    if let Ok(d) = std::env::var("BEVCON_RENDER_DIR") {
        std::fs::copy(&out, std::path::Path::new(&d).join("overlay.png")).unwrap();
    }
    let px = |x: f64, y: f64| back.get_pixel(x.floor() as u32, y.floor() as u32).0;

    // CAM_FRONT: the truck's bottom front and back edges in the truck colour
    let cam = rig.cameras.iter().find(|c| c.camera == 0).unwrap();
    let (ox, oy) = layout.camera_origin(0).unwrap();
    let project = |p: DVec3| {
        let q = cam.bev_to_image * DVec4::new(p.x, p.y, p.z, 1.0);
        assert!(q.z > 1.0, "the truck is in front of CAM_FRONT");
        DVec2::new(q.x / q.z, q.y / q.z)
    };
    let corners = truck.to_nubox().corners();
    let truck_color = class_color(DetectionClass::Truck);
    let (mut hits, mut samples) = (0, 0);
    for (i, j) in [(2, 3), (6, 7)] {
        let (a, b) = (project(corners[i]), project(corners[j]));
        for p in [a, b] {
            assert!(p.x >= 0.0 && p.y >= 0.0 && p.x < 400.0 && p.y < 225.0, "corner {p} inside CAM_FRONT");
        }
        for k in 1..10 {
            let p = a + (b - a) * (k as f64 / 10.0);
            samples += 1;
            hits += usize::from(px(p.x + ox as f64, p.y + oy as f64) == truck_color);
        }
    }
    assert!(hits >= samples * 8 / 10, "{hits} of {samples} points of the truck's edges carry its colour");
    // the TP marker square sits above the car in CAM_FRONT
    let front: Vec<[u8; 3]> = (ox..ox + 400).flat_map(|x| (oy..oy + 225).map(move |y| (x, y))).map(|(x, y)| back.get_pixel(x, y).0).collect();
    assert!(front.iter().filter(|&&c| c == TP_COLOR).count() >= 9, "a TP marker in CAM_FRONT");
    assert!(front.iter().filter(|&&c| c == FP_COLOR).count() >= 9, "an FP marker in CAM_FRONT");

    // BEV: markers at the predictions' centres, the link, the missed bus's footprint
    let at = |p: DVec2| {
        let q = layout.bev_to_canvas(p);
        px(q.x, q.y)
    };
    assert_eq!(at(DVec2::new(12.5, 2.5)), TP_COLOR);
    assert_eq!(at(DVec2::new(25.0, -2.0)), FP_COLOR);
    // the link from the TP to its ground truth, 0.5 m behind
    assert_eq!(at(DVec2::new(12.1, 2.5)), TP_COLOR);
    let fp = bus.footprint();
    let left = (0..4)
        .map(|k| (fp[k] + fp[(k + 1) % 4]) / 2.0)
        .min_by(|a, b| layout.bev_to_canvas(*a).x.total_cmp(&layout.bev_to_canvas(*b).x))
        .unwrap();
    assert_eq!(at(left), MISS_COLOR, "the missed bus's left side");
    assert_eq!(at(cone.footprint()[0]), IGNORED_COLOR, "a box the evaluation leaves out");
    // not blank: camera images, lidar and text give many colours
    let distinct: std::collections::HashSet<[u8; 3]> = back.pixels().map(|p| p.0).collect();
    assert!(distinct.len() > 200, "{} colours", distinct.len());
}
