use stereonav_pipeline::{Pipeline, PipelineConfig};
fn run(name: &str, scene: &stereonav_sim::Scene) -> Result<(), Box<dyn std::error::Error>> {
    let r = stereonav_sim::render(scene)?;
    let cam = scene.camera_model()?;
    let mut p = Pipeline::new(&cam, &PipelineConfig::default())?;
    let out = p.process(&r.left, &r.right)?;
    let rep = out.report();
    println!("== {name}: true mount {:?}", scene.mount);
    println!("calib {:?}", rep.calibration);
    println!(
        "residual {:.4}% timing {:?}",
        rep.floor_residual_fraction * 100.0,
        rep.timing_ms
    );
    for c in &rep.clusters {
        println!(
            "  {:?} n={} c={:?} min={:?} max={:?} near={:.2} unsafe={:?}",
            c.kind, c.pixels, c.centroid_m, c.min_m, c.max_m, c.nearest_m, c.unsafe_min_m
        );
    }
    for w in &rep.warnings {
        println!("  warn {:?}", w);
    }
    Ok(())
}
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut e = stereonav_sim::scenes::empty_floor();
    e.nominal_mount = Some(stereonav_pipeline::camera::MountJson {
        pitch_deg: 28.0,
        height_m: 0.53,
        roll_deg: 0.0,
    });
    run("empty", &e)?;
    e.mount.roll_deg = 4.0;
    run("empty roll 4", &e)?;
    let room = stereonav_sim::scenes::room();
    run("room", &room)?;
    for b in room.obstacles_in_ground_frame() {
        println!("  true box {:?}", b);
    }
    for b in room.drops_in_ground_frame() {
        println!("  true drop {:?}", b);
    }
    Ok(())
}
