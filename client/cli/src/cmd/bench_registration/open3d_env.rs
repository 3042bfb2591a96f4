//! Installs Open3D for `sa6d bench registration --open3d` into the set-up cache and makes it
//! importable without root: when the wheel's import fails for want of the Debian library
//! libusb-1.0-0, the package is fetched with `apt-get download`, unpacked with `dpkg-deb -x` into
//! the cache, and the Python process gets its directory on `LD_LIBRARY_PATH`.

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Instant;

use anyhow::{bail, Context};

/// Open3D wheel installed into the cache (the CPU build of the 0.20 release).
pub const OPEN3D_REQUIREMENT: &str = "open3d-cpu==0.20.0";
/// Debian package whose shared library the Open3D wheel links against.
const LIBUSB_PACKAGE: &str = "libusb-1.0-0";
const LIBUSB_SONAME: &str = "libusb-1.0.so.0";

/// A Python that imports Open3D, with the extra library directory it needs (if any).
pub struct Open3dPython {
    /// The venv's interpreter.
    pub python: PathBuf,
    /// Directory to prepend to `LD_LIBRARY_PATH` (a libusb unpacked into the cache).
    pub lib_dir: Option<PathBuf>,
}

impl Open3dPython {
    /// A command running this Python with the library path set.
    pub fn command(&self) -> Command {
        let mut c = Command::new(&self.python);
        if let Some(dir) = &self.lib_dir {
            c.env("LD_LIBRARY_PATH", prepend_path(dir));
        }
        c
    }
}

fn prepend_path(dir: &Path) -> OsString {
    let mut v = OsString::from(dir.as_os_str());
    if let Some(old) = std::env::var_os("LD_LIBRARY_PATH").filter(|o| !o.is_empty()) {
        v.push(":");
        v.push(old);
    }
    v
}

fn try_import(py: &Open3dPython) -> std::io::Result<Output> {
    py.command()
        .args(["-c", "import open3d; print(open3d.__version__)"])
        .output()
}

fn imports(py: &Open3dPython) -> bool {
    try_import(py).is_ok_and(|o| o.status.success())
}

/// Creates `<cache>/open3d-venv` and installs Open3D on first use; returns a Python that imports it.
pub fn ensure_open3d(cache: &Path) -> anyhow::Result<Open3dPython> {
    let venv = cache.join("open3d-venv");
    let libs = cache.join("system-libs");
    let unpacked = find_file(&libs, LIBUSB_SONAME).and_then(|p| p.parent().map(Path::to_path_buf));
    let mut py = Open3dPython {
        python: venv.join("bin/python"),
        lib_dir: None,
    };
    if imports(&py) {
        return Ok(py);
    }
    if let Some(dir) = &unpacked {
        py.lib_dir = Some(dir.clone());
        if imports(&py) {
            return Ok(py);
        }
        py.lib_dir = None;
    }
    if !venv.join("bin/pip").exists() || try_import(&py).is_ok_and(|o| no_module(&o)) {
        install(&venv)?;
    }
    let o = try_import(&py).context("running the venv's python")?;
    if o.status.success() {
        return Ok(py);
    }
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    if !err.contains("libusb") {
        bail!("open3d does not import: {}", last_line(&err));
    }
    let dir = match unpacked {
        Some(d) => d,
        None => fetch_libusb(&libs).with_context(|| {
            format!(
                "open3d needs the system library {LIBUSB_PACKAGE} ({}), and fetching it without \
                 root failed; install it with: apt-get install {LIBUSB_PACKAGE}",
                last_line(&err)
            )
        })?,
    };
    py.lib_dir = Some(dir);
    let o = try_import(&py)?;
    if !o.status.success() {
        bail!(
            "open3d does not import even with the unpacked {LIBUSB_PACKAGE}: {}\n(install it with: apt-get install {LIBUSB_PACKAGE})",
            last_line(&String::from_utf8_lossy(&o.stderr))
        );
    }
    eprintln!(
        "using {LIBUSB_SONAME} unpacked into {}",
        py.lib_dir.as_deref().unwrap_or(Path::new("")).display()
    );
    Ok(py)
}

fn no_module(o: &Output) -> bool {
    !o.status.success() && String::from_utf8_lossy(&o.stderr).contains("No module named")
}

fn last_line(s: &str) -> &str {
    s.lines().last().unwrap_or("")
}

fn install(venv: &Path) -> anyhow::Result<()> {
    eprintln!(
        "installing {OPEN3D_REQUIREMENT} into {} (once)",
        venv.display()
    );
    let started = Instant::now();
    if !venv.join("bin/pip").exists() {
        let st = Command::new("python3")
            .args(["-m", "venv"])
            .arg(venv)
            .status()
            .context("running python3 -m venv")?;
        if !st.success() {
            bail!("python3 -m venv {} failed", venv.display());
        }
    }
    let st = Command::new(venv.join("bin/pip"))
        .args(["install", "-q", OPEN3D_REQUIREMENT])
        .status()
        .context("running pip")?;
    if !st.success() {
        bail!("pip install {OPEN3D_REQUIREMENT} failed");
    }
    eprintln!("installed in {:.0} s", started.elapsed().as_secs_f64());
    Ok(())
}

/// Downloads the Debian package (no root needed) and unpacks it under `libs`; returns the
/// directory holding the shared library.
fn fetch_libusb(libs: &Path) -> anyhow::Result<PathBuf> {
    let debs = libs.join("debs");
    std::fs::create_dir_all(&debs).with_context(|| format!("creating {}", debs.display()))?;
    eprintln!(
        "fetching {LIBUSB_PACKAGE} with apt-get download into {}",
        debs.display()
    );
    let o = Command::new("apt-get")
        .args(["download", LIBUSB_PACKAGE])
        .current_dir(&debs)
        .output()
        .context("running apt-get download")?;
    if !o.status.success() {
        bail!(
            "apt-get download {LIBUSB_PACKAGE} failed: {}",
            last_line(&String::from_utf8_lossy(&o.stderr))
        );
    }
    let deb = std::fs::read_dir(&debs)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|x| x == "deb")
                && p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with(LIBUSB_PACKAGE))
        })
        .max()
        .context("apt-get download left no .deb")?;
    let root = libs.join("root");
    let st = Command::new("dpkg-deb")
        .arg("-x")
        .arg(&deb)
        .arg(&root)
        .status()
        .context("running dpkg-deb -x")?;
    if !st.success() {
        bail!("dpkg-deb -x {} failed", deb.display());
    }
    find_file(&root, LIBUSB_SONAME)
        .and_then(|p| p.parent().map(Path::to_path_buf))
        .with_context(|| format!("{LIBUSB_SONAME} not found in {}", deb.display()))
}

/// First file named `name` under `dir` (depth-first, sorted, a few levels deep).
fn find_file(dir: &Path, name: &str) -> Option<PathBuf> {
    fn walk(dir: &Path, name: &str, depth: usize) -> Option<PathBuf> {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
            .ok()?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .collect();
        entries.sort();
        for p in &entries {
            if p.file_name().is_some_and(|n| n == name) {
                return Some(p.clone());
            }
        }
        if depth == 0 {
            return None;
        }
        entries
            .iter()
            .filter(|p| p.is_dir())
            .find_map(|p| walk(p, name, depth - 1))
    }
    walk(dir, name, 6)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_an_unpacked_library_and_prepends_it() {
        let base = std::env::temp_dir().join(format!("sa6d-open3d-env-{}", std::process::id()));
        let lib = base.join("root/usr/lib/x86_64-linux-gnu");
        std::fs::create_dir_all(&lib).unwrap();
        std::fs::write(lib.join(LIBUSB_SONAME), b"").unwrap();
        let found = find_file(&base, LIBUSB_SONAME);
        let absent = find_file(&base, "absent.so");
        std::fs::remove_dir_all(&base).unwrap();
        assert_eq!(found.unwrap(), lib.join(LIBUSB_SONAME));
        assert!(absent.is_none());
        let p = prepend_path(&lib);
        assert!(p.to_string_lossy().starts_with(&*lib.to_string_lossy()));
    }
}
