//! Process-wide allocator settings.

/// Makes glibc keep freed memory for reuse instead of handing it back to the kernel; call it first thing in `main`
/// (the `matfusion` tool and the benches do). Returns whether the settings took (always false off glibc).
///
/// By default glibc serves blocks above a threshold that adapts between 128 KiB and 32 MiB with their own mappings,
/// unmaps them when freed, and trims free memory above twice that threshold off the heap's top: the buffers of every
/// frame (images, pyramids, network activations, CRF marginals) then come back as fresh pages that fault in one by
/// one. Serving everything below 256 MiB from the heap and trimming only past 1 GiB of free memory halves the page
/// faults of `matfusion run` on TUM fr1/rpy and cuts its CPU time by up to a seventh at 2–4 % more peak memory (the
/// README's measurements, 2026-12-20). Both are set: setting one turns glibc's adaptation of the other off (the
/// trim threshold alone gave five times the faults).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
pub fn keep_freed_memory() -> bool {
    const MMAP_THRESHOLD: libc::c_int = 256 << 20;
    const TRIM_THRESHOLD: libc::c_int = 1 << 30;
    // SAFETY: mallopt only changes allocator parameters; it takes glibc's allocator lock itself.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
            && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
    }
}

/// See the glibc version: other C libraries keep their defaults.
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
pub fn keep_freed_memory() -> bool {
    false
}

#[cfg(test)]
mod tests {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[test]
    fn glibc_accepts_the_allocator_settings() {
        // mallopt rejects values it cannot use (an mmap threshold above its limit would silently stay adaptive).
        assert!(super::keep_freed_memory());
    }
}
