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
