//! Which instruction set the hand-written kernels use, decided in one place.
//!
//! The binaries are built for a baseline CPU (see `.cargo/config.toml`), so every fast path is
//! chosen here at run time: the best this CPU has, or the one `DCE_KERNELS` names
//! (`portable`, `avx2`, `avx512`, `neon`) so that each path can be run and timed on one
//! machine. The choice is made once per process and cached.
//!
//! What it governs: the register-blocked GEMM of the direct convolutions, of the transposed
//! convolutions by phase and of the GEMM tiles whose column matrix is read in place
//! ([`super::micro`]), and the ray packets of the collision image (`collision::cast`). The
//! `gemm` crate (the remaining GEMM tiles, the weight gradients, candle's own matmuls) makes
//! its own choice from the CPU and cannot be held to a lower one: on an AVX-512 machine it runs
//! AVX-512 under every setting.

use std::fmt;
use std::sync::OnceLock;

/// The environment variable that overrides the choice.
pub const ENV: &str = "DCE_KERNELS";

/// An instruction set the kernels have a path for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Isa {
    /// No hand-written SIMD: im2col tiles through the `gemm` crate, scalar ray packets.
    Portable,
    /// x86-64 AVX2 + FMA, 8 lanes.
    Avx2,
    /// x86-64 AVX-512F, 16 lanes.
    Avx512,
    /// aarch64 Advanced SIMD (NEON), 4 lanes.
    Neon,
}

/// `DCE_KERNELS` names a path this build or this CPU does not have, or nothing known.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum IsaError {
    #[error("{ENV}={0:?} is not a kernel path (expected one of: portable, avx2, avx512, neon)")]
    Unknown(String),
    #[error("{ENV}={wanted} asks for a kernel path this CPU does not have (it has: {has})")]
    Unsupported { wanted: Isa, has: String },
}

impl fmt::Display for Isa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl Isa {
    /// Every path, fastest last.
    pub const ALL: [Isa; 4] = [Isa::Portable, Isa::Neon, Isa::Avx2, Isa::Avx512];

    /// The name `DCE_KERNELS` takes.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
            Isa::Neon => "neon",
        }
    }

    /// Parses a `DCE_KERNELS` value (case and surrounding blanks ignored).
    pub fn parse(s: &str) -> Result<Isa, IsaError> {
        let t = s.trim().to_ascii_lowercase();
        Isa::ALL
            .into_iter()
            .find(|i| i.name() == t)
            .ok_or_else(|| IsaError::Unknown(s.to_string()))
    }

    /// Whether this CPU (and this build's target) runs the path.
    pub fn supported(self) -> bool {
        match self {
            Isa::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "aarch64")]
            Isa::Neon => std::arch::is_aarch64_feature_detected!("neon"),
            #[allow(unreachable_patterns)] // every arm above exists on some target only
            _ => false,
        }
    }

    /// The paths this CPU runs, slowest first.
    pub fn available() -> Vec<Isa> {
        Isa::ALL.into_iter().filter(|i| i.supported()).collect()
    }

    /// The fastest path this CPU runs.
    pub fn best() -> Isa {
        Isa::available().pop().unwrap_or(Isa::Portable)
    }

    /// The path `value` (a `DCE_KERNELS` setting; None or empty = unset) selects here.
    pub fn select(value: Option<&str>) -> Result<Isa, IsaError> {
        match value.map(str::trim).filter(|v| !v.is_empty()) {
            None => Ok(Isa::best()),
            Some(v) => {
                let wanted = Isa::parse(v)?;
                if wanted.supported() {
                    Ok(wanted)
                } else {
                    let has: Vec<&str> = Isa::available().into_iter().map(Isa::name).collect();
                    Err(IsaError::Unsupported {
                        wanted,
                        has: has.join(", "),
                    })
                }
            }
        }
    }

    /// The path this process runs: `DCE_KERNELS`, or the best, decided on first use.
    pub fn selected() -> Result<Isa, IsaError> {
        static SELECTED: OnceLock<Result<Isa, IsaError>> = OnceLock::new();
        SELECTED
            .get_or_init(|| Isa::select(std::env::var(ENV).ok().as_deref()))
            .clone()
    }

    /// [`Isa::selected`] for the kernels' inner loops, which have no error to return: the
    /// public entry points ([`super::conv2d`], ...) and the CLI check [`Isa::selected`] first,
    /// so a bad setting is reported there; reached without that check it runs the portable
    /// path, which every CPU has.
    pub(crate) fn current() -> Isa {
        Isa::selected().unwrap_or(Isa::Portable)
    }

    /// This path where the CPU runs it, else the portable one: for safe functions handed an
    /// instruction set they cannot trust.
    pub(crate) fn or_portable(self) -> Isa {
        if self.supported() {
            self
        } else {
            Isa::Portable
        }
    }

    /// Whether the register-blocked GEMM of [`super::micro`] has a kernel for this path.
    pub(crate) fn has_micro_kernel(self) -> bool {
        self != Isa::Portable
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_parse_and_unknown_or_missing_paths_are_errors() {
        assert_eq!(Isa::select(None), Ok(Isa::best()));
        assert_eq!(Isa::select(Some("  ")), Ok(Isa::best()));
        assert_eq!(Isa::select(Some("Portable ")), Ok(Isa::Portable));
        let err = Isa::select(Some("sse9")).unwrap_err();
        assert_eq!(err, IsaError::Unknown("sse9".into()));
        assert!(err.to_string().contains("portable, avx2, avx512, neon"));
        for isa in Isa::ALL {
            match Isa::select(Some(isa.name())) {
                Ok(got) => {
                    assert_eq!(got, isa);
                    assert!(isa.supported());
                }
                Err(e) => {
                    assert!(!isa.supported());
                    assert!(matches!(e, IsaError::Unsupported { wanted, .. } if wanted == isa));
                    assert!(e.to_string().contains("portable"), "{e}");
                }
            }
        }
        // The best is the last available and the portable path is always there.
        let avail = Isa::available();
        assert_eq!(avail[0], Isa::Portable);
        assert_eq!(*avail.last().unwrap(), Isa::best());
        #[cfg(target_arch = "aarch64")]
        assert!(!Isa::Avx2.supported() && !Isa::Avx512.supported());
        #[cfg(target_arch = "x86_64")]
        assert!(!Isa::Neon.supported());
    }
}
