//! Replaying an episode in `sumo-gui` (`macacc simulate --env atsc --gui`).
//!
//! The GUI is the same simulator behind the same TraCI client: the
//! environment starts `sumo-gui` in place of `sumo` with the same
//! configuration, seed and flags, plus the GUI's own flags (start at once,
//! quit when the client closes, no delay of its own), so the episode and
//! its CSV are the headless run's. The delay for watching is the caller's
//! (a sleep between control steps), which leaves the simulation alone.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};

use super::AtscError;
use super::network::tool_command;

/// The GUI binary of Debian's `sumo` package.
pub const DEFAULT_BINARY: &str = "sumo-gui";

/// The id of sumo-gui's first (and only) view.
pub const VIEW: &str = "View #0";

/// How to start the GUI.
#[derive(Debug, Clone, PartialEq)]
pub struct GuiOptions {
    /// The GUI binary (a name on PATH or a path).
    pub binary: String,
    /// The main window's size in pixels (the screenshot's is the view's,
    /// a little smaller).
    pub window: (u32, u32),
}

impl Default for GuiOptions {
    fn default() -> Self {
        Self {
            binary: DEFAULT_BINARY.to_string(),
            window: (1280, 960),
        }
    }
}

impl GuiOptions {
    /// Check that the GUI can start: an X display is named (`display`, the
    /// value of `DISPLAY`) and the binary exists.
    pub fn check(&self, display: Option<&OsStr>) -> Result<(), AtscError> {
        if display.is_none_or(OsStr::is_empty) {
            return Err(AtscError::NoDisplay);
        }
        match tool_command(&self.binary) {
            Ok(_) => Ok(()),
            Err(AtscError::Missing(b)) => Err(AtscError::MissingGui(b)),
            Err(e) => Err(e),
        }
    }

    /// The GUI's arguments after the simulation's own.
    pub fn args(&self) -> Vec<String> {
        vec![
            "--start".into(),
            "--quit-on-end".into(),
            "--delay".into(),
            "0".into(),
            // Settings kept from a user's earlier session (a viewport, a
            // delay) must not change what the replay shows.
            "--registry-viewport".into(),
            "false".into(),
            "--window-size".into(),
            format!("{},{}", self.window.0, self.window.1),
        ]
    }
}

/// Where sumo-gui writes the screenshot `path` before it is whole: a
/// directory of ours beside the target (so the rename stays on one file
/// system; removed on drop, and on a terminating signal), the file inside
/// it named as the target, so it ends in `.png`, which is how sumo-gui
/// picks the format.
pub struct TemporaryShot {
    dir: PathBuf,
    pub file: PathBuf,
    _registration: crate::procs::TempRegistration,
}

impl TemporaryShot {
    pub fn new(path: &Path) -> Result<Self, AtscError> {
        let name = path.file_name().unwrap_or_default();
        let mut dir_name = std::ffi::OsString::from(".");
        dir_name.push(name);
        dir_name.push(format!(".{}.tmp", std::process::id()));
        let dir = path.with_file_name(dir_name);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).map_err(|e| {
            AtscError::Tool(format!(
                "cannot create {} for the screenshot: {e}",
                dir.display()
            ))
        })?;
        Ok(Self {
            file: dir.join(name),
            _registration: crate::procs::TempRegistration::new(dir.clone()),
            dir,
        })
    }

    /// Wait for the whole file (see [`wait_for_png`]) and move it to `path`.
    pub fn finish(self, path: &Path) -> Result<(), AtscError> {
        wait_for_png(&self.file, 100)?;
        std::fs::rename(&self.file, path).map_err(|e| {
            AtscError::Tool(format!(
                "cannot move the screenshot to {}: {e}",
                path.display()
            ))
        })
    }
}

impl Drop for TemporaryShot {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Wait for sumo-gui's screenshot `path` to be a whole PNG file (the GUI
/// writes it from its drawing thread, possibly after the TraCI answer),
/// at most `tries` times 100 ms.
pub fn wait_for_png(path: &Path, tries: usize) -> Result<(), AtscError> {
    for _ in 0..tries {
        if let Ok(b) = std::fs::read(path)
            && png_is_whole(&b)
        {
            return Ok(());
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    Err(AtscError::Tool(format!(
        "sumo-gui did not write the screenshot {} (a PNG file)",
        path.display()
    )))
}

/// Whether `b` is a PNG file that ends with its IEND chunk.
fn png_is_whole(b: &[u8]) -> bool {
    const SIG: &[u8] = b"\x89PNG\r\n\x1a\n";
    const IEND: &[u8] = b"\0\0\0\0IEND\xae\x42\x60\x82";
    b.starts_with(SIG) && b.ends_with(IEND)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_display_says_how_to_get_one() {
        let g = GuiOptions::default();
        for d in [None, Some(OsStr::new(""))] {
            let e = g.check(d).unwrap_err().to_string();
            assert!(e.contains("DISPLAY") && e.contains("xvfb-run"), "{e}");
        }
    }

    #[test]
    fn a_missing_gui_names_the_package() {
        let g = GuiOptions {
            binary: "macacc-no-such-sumo-gui".into(),
            ..GuiOptions::default()
        };
        let e = g.check(Some(OsStr::new(":0"))).unwrap_err().to_string();
        assert!(
            e.contains("macacc-no-such-sumo-gui") && e.contains("apt-get install sumo"),
            "{e}"
        );
    }

    #[test]
    fn gui_flags_start_quit_and_size_the_window() {
        let a = GuiOptions {
            window: (800, 600),
            ..GuiOptions::default()
        }
        .args();
        for f in ["--start", "--quit-on-end"] {
            assert!(a.iter().any(|x| x == f), "{f} missing in {a:?}");
        }
        let at = |f: &str| a.iter().position(|x| x == f).map(|i| a[i + 1].as_str());
        assert_eq!(at("--window-size"), Some("800,600"));
        assert_eq!(at("--delay"), Some("0"));
    }

    #[test]
    fn the_temporary_screenshot_sits_beside_the_target_as_a_png() {
        let d = std::env::temp_dir().join(format!("macacc-gui-test-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let target = d.join("shot.png");
        let t = TemporaryShot::new(&target).unwrap();
        assert_eq!(t.file.file_name(), target.file_name());
        let dir = t.file.parent().unwrap().to_path_buf();
        assert_eq!(dir.parent(), Some(d.as_path()));
        let png = [&b"\x89PNG\r\n\x1a\n"[..], b"\0\0\0\0IEND\xae\x42\x60\x82"].concat();
        std::fs::write(&t.file, &png).unwrap();
        t.finish(&target).unwrap();
        assert_eq!(std::fs::read(&target).unwrap(), png);
        assert!(!dir.exists(), "the temporary directory is left");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_png_is_whole_only_with_its_end_chunk() {
        let mut b = b"\x89PNG\r\n\x1a\n".to_vec();
        assert!(!png_is_whole(&b));
        b.extend_from_slice(b"\0\0\0\0IEND\xae\x42\x60\x82");
        assert!(png_is_whole(&b));
        assert!(!png_is_whole(&b[1..]));
    }
}
