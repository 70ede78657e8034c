//! Atomic PNG output: encoded straight into [`valuerl_fs::write_with`]'s temporary file,
//! fsynced and renamed over the target.

use std::io::Write;
use std::path::Path;

use crate::PlotError;

/// Limit on either side of a figure, in pixels (keeps buffers sane).
pub const MAX_SIDE: u32 = 16_384;

fn io(path: &Path, source: std::io::Error) -> PlotError {
    PlotError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes a row-major RGB8 buffer as a PNG at `path`, atomically: the image is
/// encoded into a temporary file in the same directory, which is then renamed
/// over `path`, so readers never see a half-written file.
///
/// Errors (naming `path`) when the buffer length is not `width * height * 3`,
/// a side is 0 or above [`MAX_SIDE`], or the directory is not writable.
pub fn write_rgb_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), PlotError> {
    if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
        return Err(PlotError::InvalidFigure {
            path: path.to_path_buf(),
            reason: format!(
                "image size {width}x{height} is outside 1..={MAX_SIDE} pixels per side"
            ),
        });
    }
    let expected = width as usize * height as usize * 3;
    if rgb.len() != expected {
        return Err(PlotError::InvalidFigure {
            path: path.to_path_buf(),
            reason: format!(
                "RGB buffer has {} bytes, {width}x{height}x3 needs {expected}",
                rgb.len()
            ),
        });
    }
    if path.file_name().is_none() {
        return Err(io(
            path,
            std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "the path has no file name",
            ),
        ));
    }
    valuerl_fs::write_with(path, |w| -> Result<(), PlotError> {
        let mut enc = png::Encoder::new(&mut *w, width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let enc_err = |e: png::EncodingError| PlotError::Encode {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let mut writer = enc.write_header().map_err(enc_err)?;
        writer.write_image_data(rgb).map_err(enc_err)?;
        writer.finish().map_err(enc_err)?;
        w.flush().map_err(|e| io(path, e))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_and_replaces_atomically() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.png");
        write_rgb_png(&path, 2, 1, &[255, 0, 0, 0, 0, 255]).unwrap();
        let first = std::fs::read(&path).unwrap();
        assert_eq!(&first[1..4], b"PNG");
        write_rgb_png(&path, 1, 1, &[0, 255, 0]).unwrap();
        assert_ne!(std::fs::read(&path).unwrap(), first);
        let names: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, vec!["a.png".to_string()]);
        // Readable by others, as a figure to share (not the temporary file's 0600).
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&path).unwrap().permissions().mode();
            assert_eq!(mode & 0o044, 0o044, "mode {mode:o}");
        }
    }

    #[test]
    fn wrong_buffer_size_names_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("b.png");
        let e = write_rgb_png(&path, 2, 2, &[0; 11])
            .unwrap_err()
            .to_string();
        assert!(e.contains("b.png") && e.contains("needs 12"), "{e}");
        assert!(write_rgb_png(&path, 0, 2, &[]).is_err());
        assert!(!path.exists());
    }

    #[test]
    fn a_directory_as_target_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let e = write_rgb_png(dir.path(), 1, 1, &[0, 0, 0]).unwrap_err();
        assert!(
            matches!(e, PlotError::Io { .. } | PlotError::Fs(_)),
            "{e:?}"
        );
    }
}
