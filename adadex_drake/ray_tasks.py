"""Running independent tasks on Ray, shared by the data engine and the evaluation.

`address` is an existing cluster's address, or "local" to start one on this machine bound to 127.0.0.1
with the dashboard off. Results are yielded as tasks finish; on an interrupt or error the pending tasks
are cancelled.
"""


def run_on_ray(fn, tasks, address: str, *, local_cpus: int | None = None, max_calls: int = 0):
    """Yields fn(task) for every task, each a Ray task with one CPU; `max_calls` > 0 replaces a Ray
    worker process after that many tasks (bounds memory that tasks leave behind)."""
    import ray
    if not ray.is_initialized():
        if address == "local":
            extra = {"num_cpus": max(1, local_cpus)} if local_cpus else {}
            ray.init(include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False, **extra)
        else:
            ray.init(address=address, log_to_driver=False)
    remote = ray.remote(num_cpus=1, max_calls=max_calls)(fn)
    pending = [remote.remote(t) for t in tasks]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield ray.get(ref)
    except BaseException:
        for ref in pending:
            ray.cancel(ref)
        raise
