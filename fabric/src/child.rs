//! Child processes that do not outlive their parent: a `cairn up`, `cairn demo` or test killed
//! with SIGKILL cannot stop its children itself, and services left running on a machine hold
//! its ports and its cores (two killed test runs once left ten of them behind).

use tokio::process::Command;

/// Has the kernel send the child SIGTERM (its normal stop) when the thread that started it
/// exits, so that it stops however its parent ends. Linux only; elsewhere the parent's own stop
/// and `kill_on_drop` are all there is.
pub fn ends_with_parent(command: &mut Command) -> &mut Command {
    #[cfg(target_os = "linux")]
    {
        let parent = std::process::id();
        // SAFETY: the closure runs between fork and exec and calls only async-signal-safe
        // functions (prctl, getppid, raise); it allocates nothing.
        unsafe {
            command.pre_exec(move || {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // The parent may have died before the request was made.
                if libc::getppid() as u32 != parent {
                    libc::raise(libc::SIGTERM);
                }
                Ok(())
            });
        }
    }
    command
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use std::time::Duration;

    use super::*;

    /// The parent here is a thread that starts `sleep 30` and exits, as a killed process's
    /// threads do: the child must not sleep on.
    #[test]
    fn a_child_stops_when_the_thread_that_started_it_ends() {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("a runtime");
        let pid = std::thread::spawn(|| {
            let runtime = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .expect("a runtime");
            runtime.block_on(async {
                let child = ends_with_parent(Command::new("sleep").arg("30"))
                    .spawn()
                    .expect("sleep starts");
                child.id().expect("a pid")
            })
        })
        .join()
        .expect("the starting thread");
        runtime.block_on(async {
            let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
            // The child is not ours to wait for (its parent thread's runtime dropped it): it is
            // gone, or a zombie, once /proc says so.
            loop {
                let state = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
                let running = state.split_whitespace().nth(2).is_some_and(|s| s != "Z" && s != "X");
                if !running {
                    break;
                }
                assert!(
                    tokio::time::Instant::now() < deadline,
                    "sleep {pid} still runs 10 s after its parent thread ended"
                );
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        });
    }
}
