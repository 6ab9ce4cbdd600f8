//! Runs independent jobs (row bands of an image) on a few named scoped threads.
//!
//! Results never depend on the thread count: every job's output is a pure function of the job
//! (its rows and its own seed), so 1, 2 or 16 threads give byte-identical frames.

/// Runs `f` on every job, dealing jobs round-robin to `threads` workers (this thread is one of
/// them). Falls back to this thread alone if a worker cannot be started.
pub fn run_jobs<J: Send>(jobs: Vec<J>, threads: usize, f: impl Fn(J) + Sync) {
    let threads = threads.clamp(1, jobs.len().max(1));
    if threads == 1 {
        jobs.into_iter().for_each(&f);
        return;
    }
    let mut queues: Vec<Vec<J>> = (0..threads).map(|_| Vec::new()).collect();
    for (i, job) in jobs.into_iter().enumerate() {
        queues[i % threads].push(job);
    }
    let f = &f;
    std::thread::scope(|scope| {
        let mut mine = Vec::new();
        for (i, queue) in queues.into_iter().enumerate() {
            if i == 0 {
                mine = queue;
                continue;
            }
            // The queue is handed over through a channel after the spawn succeeded, so a
            // failed spawn leaves it here to run on this thread.
            let (tx, rx) = std::sync::mpsc::sync_channel::<Vec<J>>(1);
            let spawned = std::thread::Builder::new()
                .name(format!("sim-render-{i}"))
                .spawn_scoped(scope, move || {
                    if let Ok(queue) = rx.recv() {
                        queue.into_iter().for_each(f);
                    }
                });
            match spawned {
                Ok(_) => {
                    if let Err(std::sync::mpsc::SendError(queue)) = tx.send(queue) {
                        queue.into_iter().for_each(f);
                    }
                }
                Err(_) => queue.into_iter().for_each(f),
            }
        }
        mine.into_iter().for_each(f);
    });
}

/// The number of worker threads to use by default: the machine's cores, at most 8.
pub fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get().min(8))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_job_runs_once_whatever_the_thread_count() {
        for threads in [1, 2, 5] {
            let mut data = vec![0u32; 100];
            let jobs: Vec<(usize, &mut [u32])> = data.chunks_mut(7).enumerate().collect();
            run_jobs(jobs, threads, |(i, chunk)| {
                for v in chunk.iter_mut() {
                    *v += i as u32 + 1;
                }
            });
            for (k, v) in data.iter().enumerate() {
                assert_eq!(*v, (k / 7) as u32 + 1);
            }
        }
    }
}
