//! The frame picture (`stereonav process --picture`, the demo's demo.png) on a rendered
//! room: its layout, the goal on the map, the diffusion field only when a goal was asked.

use stereonav_pipeline::{Pipeline, PipelineConfig};
use stereonav_server::draw::Canvas;
use stereonav_server::picture::demo_picture;

type TestResult = Result<(), Box<dyn std::error::Error>>;

/// Pixels of the field panel (the map column's lower half) that are a saturated red or
/// blue of the colour map, which nothing else there is drawn in.
fn field_pixels(canvas: &Canvas, x0: u32) -> usize {
    let (w, h) = (canvas.width(), canvas.height());
    let mut n = 0;
    for y in h / 2..h {
        for x in x0..w {
            if let Some([r, g, b]) = canvas.pixel(x, y)
                && g < 60
                && (r > 200 || b > 200)
                && r.abs_diff(b) > 150
            {
                n += 1;
            }
        }
    }
    n
}

#[test]
fn the_picture_shows_the_map_and_the_field_only_with_a_goal() -> TestResult {
    let scene = stereonav_sim::scenes::room();
    let camera = scene.camera_model()?;
    let rendered = stereonav_sim::render(&scene)?;
    let mut pipeline = Pipeline::new(&camera, &PipelineConfig::default())?;
    let (w, h) = (camera.width, camera.height);
    let goal = [3.2, -1.0];

    let frame = pipeline.process_to(&rendered.left, &rendered.right, Some(goal))?;
    let with_goal = demo_picture(&rendered.left, &frame, camera.disparity_range(), Some(goal))?;
    // Two rows of panels, each a title strip, the image and a key strip; a map column.
    assert_eq!(with_goal.height(), 2 * (20 + h + 36));
    assert!(with_goal.width() > 2 * w + 140, "{}", with_goal.width());
    let field_with_goal = field_pixels(&with_goal, 2 * w);
    assert!(field_with_goal > 5000, "{field_with_goal} field pixels");

    let frame = pipeline.process_to(&rendered.left, &rendered.right, None)?;
    let without = demo_picture(&rendered.left, &frame, camera.disparity_range(), None)?;
    assert_eq!(without.width(), with_goal.width());
    // No field without a goal: what remains is the colour bar of the key.
    let field_without = field_pixels(&without, 2 * w);
    assert!(field_without < 500, "{field_without} field pixels");
    // The left image is copied unchanged below its title strip.
    let left = rendered.left.to_u8();
    let g = left[(10 * w + 10) as usize];
    assert_eq!(without.pixel(10, 20 + 10), Some([g, g, g]));
    Ok(())
}
