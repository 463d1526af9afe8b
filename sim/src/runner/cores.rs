//! Keeping the split loop's two halves on two cores.
//!
//! Left to the scheduler, the halves of [`super::Teleop::run_split`] often
//! share a core for part of a run: a thread spawned from a busy one starts
//! on the spawner's core, and a half preempted on its own core (by a kernel
//! worker, say) may be moved onto the other's, where the two then take
//! turns through the waiting half's yields. Measured on this project's
//! 2-vCPU machines, a split run without this placement took the median of
//! 12 runs from about 600x down to about 330x real time. So for a split
//! session the slave's half stays on the core it is on, the master's half
//! runs anywhere else, and the caller gets its cores back afterwards.
//! Only placement: the run is the same wherever its threads run, and where
//! it cannot be set nothing changes.

/// Where the calling thread is and may go: (the core it is on now, the
/// cores it may run on less that one, the cores it may run on); None if
/// that leaves no other core (or the OS does not say).
pub fn split() -> Option<(CoreSet, CoreSet, CoreSet)> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: sched_getcpu has no preconditions; sched_getaffinity writes
        // one cpu_set_t into the valid pointer of the size given; CPU_SET,
        // CPU_CLR and CPU_COUNT stay inside it (the CPU is checked against
        // its size first).
        unsafe {
            let cpu = libc::sched_getcpu();
            let mut others: libc::cpu_set_t = std::mem::zeroed();
            if cpu < 0
                || cpu as usize >= 8 * std::mem::size_of::<libc::cpu_set_t>()
                || libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut others)
                    != 0
            {
                return None;
            }
            let allowed = others;
            let mut here: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(cpu as usize, &mut here);
            libc::CPU_CLR(cpu as usize, &mut others);
            (libc::CPU_COUNT(&others) > 0).then_some((
                CoreSet(here),
                CoreSet(others),
                CoreSet(allowed),
            ))
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        None
    }
}

/// A set of cores a thread may run on.
#[derive(Clone, Copy)]
pub struct CoreSet(#[cfg(target_os = "linux")] libc::cpu_set_t);

impl CoreSet {
    /// Restrict the calling thread to these cores; whether the OS agreed.
    pub fn enter(&self) -> bool {
        #[cfg(target_os = "linux")]
        {
            // SAFETY: one valid cpu_set_t of the size given.
            unsafe {
                libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &self.0) == 0
            }
        }
        #[cfg(not(target_os = "linux"))]
        {
            false
        }
    }
}

/// Keeps the calling thread on one core until dropped, then gives it back
/// the cores it had (also when the session unwinds).
pub struct Stay {
    back_to: Option<CoreSet>,
}

impl Stay {
    /// Stay on `here`; back to `allowed` when dropped.
    pub fn on(here: &CoreSet, allowed: CoreSet) -> Stay {
        Stay {
            back_to: here.enter().then_some(allowed),
        }
    }
}

impl Drop for Stay {
    fn drop(&mut self) {
        if let Some(allowed) = &self.back_to {
            allowed.enter();
        }
    }
}
