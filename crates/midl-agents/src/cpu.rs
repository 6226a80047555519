//! The kind of CPU a run computes on, as its checkpoints record it.
//!
//! midl-core's products and element-wise passes give the same bits on every instruction set
//! (its kernels for AVX-512, AVX2 and portable code each sum in one order), but not all of a
//! run's arithmetic is midl's own: some ops call the C library's math functions (`ln`, `powf`,
//! every `f64` op), MuJoCo's physics is compiled C, and both may pick their code by CPU. A run
//! resumed on another kind of CPU (a requeued cluster job landing on another node) may then no
//! longer end with the bytes of a run never interrupted. So a checkpoint keeps the kinds its
//! run has computed on, and a resume on another kind says so on stderr and in `result.json`
//! (`cpu_note`).

use serde::{Deserialize, Serialize};

/// One kind of CPU: its model and the product kernel midl uses on it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CpuKind {
    /// The `model name` of `/proc/cpuinfo` (`unknown` where there is none).
    pub model: String,
    /// The widest instruction set midl-core's kernels run on it: `avx512f`, `avx2` (with FMA)
    /// or `generic`.
    pub kernel: String,
}

impl CpuKind {
    /// The CPU this process runs on, from `/proc/cpuinfo`.
    pub fn current() -> Self {
        Self::from_cpuinfo(&std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default())
    }

    /// The kind that a `/proc/cpuinfo` text describes (its first processor).
    pub fn from_cpuinfo(text: &str) -> Self {
        let field = |name: &str| {
            text.lines().find_map(|line| {
                let (key, value) = line.split_once(':')?;
                (key.trim() == name).then(|| value.trim().to_owned())
            })
        };
        let flags = field("flags").unwrap_or_default();
        let has = |flag: &str| flags.split_whitespace().any(|f| f == flag);
        let kernel = if has("avx512f") {
            "avx512f"
        } else if has("avx2") && has("fma") {
            "avx2"
        } else {
            "generic"
        };
        CpuKind {
            model: field("model name").unwrap_or_else(|| "unknown".to_owned()),
            kernel: kernel.to_owned(),
        }
    }
}

impl std::fmt::Display for CpuKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({} products)", self.model, self.kernel)
    }
}

/// The kinds of a run resumed on `here` from a checkpoint that recorded `saved` (oldest first;
/// empty for a checkpoint that predates the record): `here` is added unless it is the last.
pub fn resumed_on(mut saved: Vec<CpuKind>, here: CpuKind) -> Vec<CpuKind> {
    if saved.last() != Some(&here) {
        saved.push(here);
    }
    saved
}

/// The sentence that stderr and `result.json` carry when a run computed on more than one kind
/// of CPU (`kinds` as [`resumed_on`] gives them), else `None`.
pub fn note(kinds: &[CpuKind]) -> Option<String> {
    let mut distinct: Vec<&CpuKind> = Vec::new();
    for k in kinds {
        if !distinct.contains(&k) {
            distinct.push(k);
        }
    }
    (distinct.len() > 1).then(|| {
        let list: Vec<String> = kinds.iter().map(ToString::to_string).collect();
        format!(
            "this run was resumed on another kind of CPU (it ran on {}, in that order); its \
             numbers may differ from those of a run on one kind of CPU",
            list.join(", then ")
        )
    })
}

/// Warns on stderr when the resumed run's `kinds` (from [`resumed_on`]) end on another kind
/// than its checkpoint's.
pub(crate) fn warn_if_moved(kinds: &[CpuKind]) {
    if let [.., before, now] = kinds {
        eprintln!(
            "warning: resuming on {now}, from a checkpoint written on {before}: the C library's \
             math functions may round differently there, so the run may not end with the bytes \
             of a run on one kind of CPU"
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const INTEL: &str =
        "processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Intel(R) Xeon(R) \
        Platinum 8481C CPU @ 2.70GHz\nflags\t\t: fpu sse2 avx avx2 fma avx512f avx512dq\n\n\
        processor\t: 1\nmodel name\t: other\n";
    const AMD: &str = "processor\t: 0\nmodel name\t: AMD EPYC 7B13\nflags\t\t: fpu avx avx2 fma\n";

    #[test]
    fn the_kind_is_the_model_name_and_the_product_path() {
        let intel = CpuKind::from_cpuinfo(INTEL);
        assert_eq!(intel.model, "Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz");
        assert_eq!(intel.kernel, "avx512f");
        assert_eq!(CpuKind::from_cpuinfo(AMD).kernel, "avx2");
        let bare = CpuKind::from_cpuinfo("");
        assert_eq!(
            (bare.model.as_str(), bare.kernel.as_str()),
            ("unknown", "generic")
        );
        // `avx512f` must be a whole flag, not a prefix of another.
        let k = CpuKind::from_cpuinfo("model name: x\nflags: avx512fx avx2\n");
        assert_eq!(k.kernel, "generic");
    }

    #[test]
    fn a_resume_on_another_kind_is_noted_and_one_on_the_same_is_not() {
        let (intel, amd) = (CpuKind::from_cpuinfo(INTEL), CpuKind::from_cpuinfo(AMD));
        let same = resumed_on(vec![intel.clone()], intel.clone());
        assert_eq!(same, vec![intel.clone()]);
        assert_eq!(note(&same), None);
        let moved = resumed_on(vec![intel.clone()], amd.clone());
        assert_eq!(moved, vec![intel.clone(), amd.clone()]);
        let text = note(&moved).unwrap();
        assert!(text.contains("AMD EPYC 7B13 (avx2 products)"), "{text}");
        assert!(text.contains("Platinum 8481C"), "{text}");
        // Back on the first kind: still a run of two kinds.
        let back = resumed_on(moved, intel.clone());
        assert_eq!(back.len(), 3);
        assert!(note(&back).is_some());
        // A checkpoint written before kinds were recorded.
        assert_eq!(resumed_on(Vec::new(), amd.clone()), vec![amd]);
    }
}
