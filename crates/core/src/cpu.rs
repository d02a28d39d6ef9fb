//! CPU features, detected once, and the kernel tier every hot kernel runs.
//!
//! Every kernel with vector variants asks this module which one to run: [`tier`] is the highest
//! [`Tier`] the CPU supports, capped by the environment variable `NLWFS_ISA` (`portable`,
//! `avx2`, `avx512`, `avx512vnni` or `amx`), so that one machine can test and time every tier
//! below its own. A kernel family implements a subset of the tiers ([`Component::tiers`]) and
//! runs the highest of them at or below [`tier`] ([`Component::tier`]). The variants of a kernel
//! compute the same operations in the same order, so every tier gives the same bits (tested per
//! kernel, and end to end by `examples/tier_digest.rs` in CI) except the fp32 CNN, whose
//! portable tier has no fused multiply-add and whose vector tiers agree to rounding.
//!
//! The CPU is read once per process (the first call); `NLWFS_ISA` is read at the same time, and
//! an unknown value is an error then ([`selection`]; [`crate::Simulator::new`] and the other
//! constructors return it, the Python module raises it as `ValueError` at import).

use crate::error::{Error, Result};
use std::sync::OnceLock;

/// The environment variable that caps the kernel tier.
pub const ENV_VAR: &str = "NLWFS_ISA";

/// A kernel tier: the instruction set a kernel variant is compiled for. Ordered from the
/// narrowest to the widest; each tier needs the features of the ones below it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Tier {
    /// Baseline code for the build target (on x86-64: SSE2, no FMA); the reference, and what
    /// other architectures run.
    Portable,
    /// x86-64 AVX2 + FMA (Intel Haswell and later, AMD Zen and later).
    Avx2,
    /// x86-64 AVX-512 F, BW, VL and DQ (with AVX2 and FMA).
    Avx512,
    /// [`Tier::Avx512`] with AVX-512 VNNI (`vpdpbusd`, `vpdpwssd` for the int8 and int16 dot
    /// products).
    Avx512Vnni,
    /// [`Tier::Avx512Vnni`] with AMX-TILE and AMX-INT8, and the process's permission for the
    /// tile state (Linux `arch_prctl(ARCH_REQ_XCOMP_PERM)`, requested once).
    Amx,
}

impl Tier {
    /// Every tier, narrowest first.
    pub const ALL: [Tier; 5] = [
        Tier::Portable,
        Tier::Avx2,
        Tier::Avx512,
        Tier::Avx512Vnni,
        Tier::Amx,
    ];

    /// The name `NLWFS_ISA` takes and `nlwfs.cpu_features()` reports.
    pub fn name(self) -> &'static str {
        match self {
            Tier::Portable => "portable",
            Tier::Avx2 => "avx2",
            Tier::Avx512 => "avx512",
            Tier::Avx512Vnni => "avx512vnni",
            Tier::Amx => "amx",
        }
    }

    /// The tier of a name (see [`Tier::name`]; case-insensitive, `vnni` for `avx512vnni`).
    pub fn parse(s: &str) -> Result<Tier> {
        Tier::parse_reason(s).map_err(|r| Error::value(ENV_VAR, r))
    }

    fn parse_reason(s: &str) -> std::result::Result<Tier, String> {
        let t = s.trim().to_ascii_lowercase();
        Tier::ALL
            .into_iter()
            .find(|x| x.name() == t || (t == "vnni" && *x == Tier::Avx512Vnni))
            .ok_or_else(|| {
                format!(
                    "{s:?} is not a kernel tier: use one of portable, avx2, avx512, avx512vnni, \
                     amx"
                )
            })
    }

    /// Whether kernels of this tier may run: the CPU supports it and `NLWFS_ISA` does not cap
    /// it away (`self <= tier()`).
    pub fn available(self) -> bool {
        self <= tier()
    }

    /// The tier the kernels run ([`tier`]): the CPU's best, capped by `NLWFS_ISA`.
    pub fn detect() -> Tier {
        tier()
    }

    /// Every available tier, narrowest first (what the per-kernel bit-identity tests loop over).
    pub fn all_available() -> Vec<Tier> {
        Tier::ALL.into_iter().filter(|t| t.available()).collect()
    }
}

impl std::fmt::Display for Tier {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The x86-64 features the kernels use, as detected on this CPU (all false elsewhere).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CpuFeatures {
    /// AVX2.
    pub avx2: bool,
    /// FMA3.
    pub fma: bool,
    /// AVX-512 Foundation.
    pub avx512f: bool,
    /// AVX-512 byte and word instructions.
    pub avx512bw: bool,
    /// AVX-512 vector-length extensions.
    pub avx512vl: bool,
    /// AVX-512 doubleword and quadword instructions.
    pub avx512dq: bool,
    /// AVX-512 VNNI (`vpdpbusd`, `vpdpwssd`).
    pub avx512vnni: bool,
    /// AVX-VNNI (the VEX-encoded 256-bit `vpdpbusd`; reported, not used yet).
    pub avx_vnni: bool,
    /// AMX tiles (with the tile state enabled by the OS).
    pub amx_tile: bool,
    /// AMX int8 (`tdpbusd`; detected together with the tiles).
    pub amx_int8: bool,
    /// The OS lets this process use the AMX tile state (requested once, Linux only).
    pub amx_permitted: bool,
}

impl CpuFeatures {
    /// The CPU's features; `ask_amx`: request the AMX tile permission (once per process) if
    /// the CPU and OS support AMX (else `amx_permitted` stays false).
    fn detect(ask_amx: bool) -> CpuFeatures {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            let amx = amx::cpu_and_os_support();
            CpuFeatures {
                avx2: has!("avx2"),
                fma: has!("fma"),
                avx512f: has!("avx512f"),
                avx512bw: has!("avx512bw"),
                avx512vl: has!("avx512vl"),
                avx512dq: has!("avx512dq"),
                avx512vnni: has!("avx512vnni"),
                avx_vnni: has!("avxvnni"),
                amx_tile: amx,
                amx_int8: amx,
                amx_permitted: amx && ask_amx && amx::request_permission(),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = ask_amx;
            CpuFeatures::default()
        }
    }

    /// The highest tier these features support.
    pub fn best_tier(&self) -> Tier {
        let avx2 = self.avx2 && self.fma;
        let avx512 = avx2 && self.avx512f && self.avx512bw && self.avx512vl && self.avx512dq;
        let vnni = avx512 && self.avx512vnni;
        let amx = vnni && self.amx_tile && self.amx_int8 && self.amx_permitted;
        match (avx2, avx512, vnni, amx) {
            (_, _, _, true) => Tier::Amx,
            (_, _, true, _) => Tier::Avx512Vnni,
            (_, true, _, _) => Tier::Avx512,
            (true, _, _, _) => Tier::Avx2,
            _ => Tier::Portable,
        }
    }
}

/// What was detected and what runs: the CPU's features, its best tier, the `NLWFS_ISA` request
/// and the tier the kernels run (the lower of the two).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Selection {
    /// The CPU's features.
    pub features: CpuFeatures,
    /// The highest tier the CPU supports.
    pub best: Tier,
    /// The tier `NLWFS_ISA` asked for, if set.
    pub requested: Option<Tier>,
    /// The tier the kernels run: `min(best, requested)`.
    pub tier: Tier,
}

static SELECTION: OnceLock<std::result::Result<Selection, String>> = OnceLock::new();

fn select() -> std::result::Result<Selection, String> {
    let requested = match std::env::var(ENV_VAR) {
        Ok(v) if v.trim().is_empty() => None,
        Ok(v) => Some(Tier::parse_reason(&v)?),
        Err(std::env::VarError::NotPresent) => None,
        Err(std::env::VarError::NotUnicode(v)) => {
            return Err(format!("{v:?} is not a kernel tier"))
        }
    };
    // The AMX tile permission is asked for only where the AMX tier may run.
    let features = CpuFeatures::detect(requested.is_none_or(|r| r >= Tier::Amx));
    let best = features.best_tier();
    let tier = requested.map_or(best, |r| r.min(best));
    Ok(Selection {
        features,
        best,
        requested,
        tier,
    })
}

/// The CPU's features and the tier selection, determined on the first call. An unknown
/// `NLWFS_ISA` is an [`Error::Value`] naming the allowed values.
pub fn selection() -> Result<&'static Selection> {
    SELECTION
        .get_or_init(select)
        .as_ref()
        .map_err(|e| Error::value(ENV_VAR, e.clone()))
}

/// The tier the kernels run (see [`Selection::tier`]).
///
/// # Panics
/// If `NLWFS_ISA` holds an unknown value. The library's constructors ([`crate::Simulator::new`],
/// the MVM and CNN builders, [`crate::atmosphere::Atmosphere::new`]) check [`selection`] first
/// and return the error instead, so that a kernel never meets it.
#[inline]
pub fn tier() -> Tier {
    match SELECTION.get() {
        Some(Ok(s)) => s.tier,
        _ => tier_slow(),
    }
}

#[cold]
fn tier_slow() -> Tier {
    match selection() {
        Ok(s) => s.tier,
        Err(e) => panic!("{e}"),
    }
}

/// A kernel family, for reporting which tier it runs ([`components`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Component {
    /// Name, as `nlwfs.cpu_features()` reports it.
    pub name: &'static str,
    /// The tiers it has variants for, narrowest first (always starting with
    /// [`Tier::Portable`]).
    pub tiers: &'static [Tier],
}

impl Component {
    const fn new(name: &'static str, tiers: &'static [Tier]) -> Self {
        Component { name, tiers }
    }

    /// The variant this component runs at the tier cap `cap`: the highest of its tiers at or
    /// below `cap`.
    pub fn tier_at(&self, cap: Tier) -> Tier {
        pick(self.tiers, cap)
    }

    /// The variant it runs now ([`tier`] as the cap).
    pub fn tier(&self) -> Tier {
        self.tier_at(tier())
    }
}

/// The highest of `tiers` (narrowest first, starting with [`Tier::Portable`]) at or below `cap`.
#[inline]
pub fn pick(tiers: &[Tier], cap: Tier) -> Tier {
    tiers
        .iter()
        .copied()
        .filter(|&t| t <= cap)
        .max()
        .unwrap_or(Tier::Portable)
}

const P: Tier = Tier::Portable;
const A2: Tier = Tier::Avx2;
const A5: Tier = Tier::Avx512;
const VN: Tier = Tier::Avx512Vnni;
const AMX: Tier = Tier::Amx;

/// Float kernels with portable, AVX2 + FMA and AVX-512 variants.
pub const FLOAT_TIERS: &[Tier] = &[P, A2, A5];
/// Integer dot-product kernels that also have an AVX-512 VNNI variant.
pub const VNNI_TIERS: &[Tier] = &[P, A2, A5, VN];
/// The int8 CNN: portable, AVX2 (`vpmaddubsw` / `vpmaddwd`), AVX-512 VNNI, AMX.
pub const CNN_INT8_TIERS: &[Tier] = &[P, A2, VN, AMX];

/// Every kernel family and its tiers.
pub const COMPONENTS: &[Component] = &[
    Component::new("sensor (exp(i phase), row strips, glue loops)", FLOAT_TIERS),
    Component::new("strip FFT", FLOAT_TIERS),
    Component::new("deformable mirror", FLOAT_TIERS),
    Component::new("atmosphere render", FLOAT_TIERS),
    Component::new("photon noise", FLOAT_TIERS),
    Component::new("Strehl and RMS", FLOAT_TIERS),
    Component::new("MVM fp32 / int16", FLOAT_TIERS),
    Component::new("MVM int8", VNNI_TIERS),
    Component::new("MVM factored (A^T s, G^-1)", FLOAT_TIERS),
    Component::new("CNN fp32", FLOAT_TIERS),
    Component::new("CNN int8", CNN_INT8_TIERS),
];

/// One line for benchmark output: the tier that runs, the CPU's best and `NLWFS_ISA` if set
/// (or the error an unknown `NLWFS_ISA` gives).
pub fn summary() -> String {
    match selection() {
        Ok(s) => match s.requested {
            Some(r) => format!(
                "kernel tier {} (CPU best {}, {ENV_VAR}={})",
                s.tier, s.best, r
            ),
            None => format!("kernel tier {} (CPU best {})", s.tier, s.best),
        },
        Err(e) => e.to_string(),
    }
}

/// Every component with the tier it runs now.
pub fn components() -> Vec<(&'static str, Tier)> {
    COMPONENTS.iter().map(|c| (c.name, c.tier())).collect()
}

/// Whether the AVX2 + FMA variants run (`tier() >= Avx2`).
#[inline]
pub fn avx2() -> bool {
    tier() >= Tier::Avx2
}

/// Whether the AVX-512 variants run (`tier() >= Avx512`).
#[inline]
pub fn avx512() -> bool {
    tier() >= Tier::Avx512
}

/// AMX detection: CPUID and XCR0 (stable Rust's feature detection does not cover AMX yet) and
/// the Linux permission for the tile data.
#[cfg(target_arch = "x86_64")]
mod amx {
    use std::arch::asm;
    use std::arch::x86_64::{__cpuid, __cpuid_count};

    /// Whether the CPU has AMX-TILE and AMX-INT8 (CPUID leaf 7 EDX bits 24/25) and the OS enabled
    /// the tile state (XCR0 bits 17/18: XTILECFG, XTILEDATA).
    pub(super) fn cpu_and_os_support() -> bool {
        let leaf0 = __cpuid(0);
        if leaf0.eax < 7 {
            return false;
        }
        let l1 = __cpuid(1);
        let l7 = __cpuid_count(7, 0);
        let osxsave = l1.ecx & (1 << 27) != 0;
        let amx = l7.edx & (1 << 24) != 0 && l7.edx & (1 << 25) != 0;
        if !(osxsave && amx) {
            return false;
        }
        let (lo, _hi): (u32, u32);
        // SAFETY: `xgetbv` with ecx = 0 (XCR0) is valid when CPUID reports OSXSAVE (checked).
        unsafe {
            asm!("xgetbv", in("ecx") 0u32, out("eax") lo, out("edx") _hi,
                 options(nomem, nostack, preserves_flags));
        }
        // XTILECFG (17) and XTILEDATA (18).
        lo & (0b11 << 17) == 0b11 << 17
    }

    /// `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0`.
    #[cfg(target_os = "linux")]
    pub(super) fn request_permission() -> bool {
        const SYS_ARCH_PRCTL: isize = 158;
        const ARCH_REQ_XCOMP_PERM: usize = 0x1023;
        const XFEATURE_XTILEDATA: usize = 18;
        let ret: isize;
        // SAFETY: the arch_prctl system call with these arguments only changes the process's
        // permitted xstate features (or fails with a negative errno); `syscall` clobbers rcx, r11.
        unsafe {
            asm!("syscall",
                 inlateout("rax") SYS_ARCH_PRCTL => ret,
                 in("rdi") ARCH_REQ_XCOMP_PERM,
                 in("rsi") XFEATURE_XTILEDATA,
                 lateout("rcx") _, lateout("r11") _,
                 options(nostack));
        }
        ret == 0
    }

    #[cfg(not(target_os = "linux"))]
    pub(super) fn request_permission() -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_is_an_error() {
        for t in Tier::ALL {
            assert_eq!(Tier::parse(t.name()).unwrap(), t);
            assert_eq!(Tier::parse(&t.name().to_uppercase()).unwrap(), t);
        }
        assert_eq!(Tier::parse("vnni").unwrap(), Tier::Avx512Vnni);
        let e = Tier::parse("avx3").unwrap_err().to_string();
        assert!(e.contains("NLWFS_ISA") && e.contains("portable"), "{e}");
    }

    #[test]
    fn best_tier_needs_every_lower_feature() {
        let mut f = CpuFeatures::default();
        assert_eq!(f.best_tier(), Tier::Portable);
        f.avx2 = true;
        assert_eq!(f.best_tier(), Tier::Portable, "AVX2 without FMA");
        f.fma = true;
        assert_eq!(f.best_tier(), Tier::Avx2);
        f.avx512f = true;
        f.avx512bw = true;
        f.avx512vl = true;
        assert_eq!(f.best_tier(), Tier::Avx2, "no AVX-512 DQ");
        f.avx512dq = true;
        assert_eq!(f.best_tier(), Tier::Avx512);
        f.amx_tile = true;
        f.amx_int8 = true;
        f.amx_permitted = true;
        assert_eq!(f.best_tier(), Tier::Avx512, "AMX without VNNI");
        f.avx512vnni = true;
        assert_eq!(f.best_tier(), Tier::Amx);
        f.amx_permitted = false;
        assert_eq!(f.best_tier(), Tier::Avx512Vnni);
    }

    #[test]
    fn components_pick_their_highest_tier_under_the_cap() {
        assert_eq!(pick(CNN_INT8_TIERS, Tier::Avx512), Tier::Avx2);
        assert_eq!(pick(CNN_INT8_TIERS, Tier::Amx), Tier::Amx);
        assert_eq!(pick(FLOAT_TIERS, Tier::Amx), Tier::Avx512);
        assert_eq!(pick(VNNI_TIERS, Tier::Portable), Tier::Portable);
        let s = selection().unwrap();
        assert_eq!(s.tier, s.requested.map_or(s.best, |r| r.min(s.best)));
        assert!(components().iter().all(|&(_, t)| t <= tier()));
        assert!(Tier::all_available().contains(&tier()));
    }
}
