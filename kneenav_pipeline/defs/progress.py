"""Progress lines for long per-frame asset work, in the Dagster run log."""


def progress_logger(context, what: str, total: int, every: int = 100, unit: str = "frames"):
    """A ``step(n)`` callback that logs ``what: done/total unit`` every ``every`` items and at the end."""
    done = {"n": 0}

    def step(n: int) -> None:
        done["n"] += n
        if done["n"] % every == 0 or done["n"] == total:
            context.log.info(f"{what}: {done['n']}/{total} {unit}")

    return step
