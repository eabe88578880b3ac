//! Writing the command line's outputs: JSON to a file or stdout, PNGs, pictures.

use crate::draw::Canvas;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use stereonav_pipeline::image::{ImageError, PngPixels, encode_png};

/// Why an output could not be written.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("cannot write {}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write to stdout")]
    Stdout(#[source] std::io::Error),
    #[error("cannot encode {}", path.display())]
    Png {
        path: PathBuf,
        #[source]
        source: ImageError,
    },
    #[error("cannot serialize the JSON output")]
    Json(#[from] serde_json::Error),
}

/// Writes `value` as pretty JSON to `out`, or to stdout.
pub fn write_json(value: &serde_json::Value, out: Option<&Path>) -> Result<(), OutputError> {
    let text = serde_json::to_string_pretty(value)? + "\n";
    match out {
        Some(p) => std::fs::write(p, text).map_err(|source| OutputError::Write {
            path: p.to_owned(),
            source,
        }),
        None => std::io::stdout()
            .lock()
            .write_all(text.as_bytes())
            .map_err(OutputError::Stdout),
    }
}

/// Writes a PNG of `pixels`.
pub fn write_png(
    path: &Path,
    width: u32,
    height: u32,
    pixels: PngPixels<'_>,
) -> Result<(), OutputError> {
    let bytes = encode_png(width, height, pixels).map_err(|source| OutputError::Png {
        path: path.to_owned(),
        source,
    })?;
    std::fs::write(path, bytes).map_err(|source| OutputError::Write {
        path: path.to_owned(),
        source,
    })
}

/// Writes a picture as an RGB PNG.
pub fn write_canvas(path: &Path, canvas: &Canvas) -> Result<(), OutputError> {
    write_png(
        path,
        canvas.width(),
        canvas.height(),
        PngPixels::Rgb8(&canvas.to_rgb()),
    )
}
