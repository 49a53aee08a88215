"""One function for per-video work: `map_videos(func, videos, jobs, scheduler)` runs func(video) for every video
and returns the results in the videos' order, whichever way they ran.

    jobs=1, scheduler=None     in this process, one video after the other (the default);
    jobs=N                     in N processes of this machine (spawn context: no state forked from the caller);
    scheduler="local"          on a Dask `distributed.LocalCluster` of `jobs` worker processes started for the call;
    scheduler="tcp://host:port" or a `distributed.Client`: on the workers of a running Dask cluster.

func must be picklable (a module-level function or a functools.partial of one) and so must its results. Work that
needs a costly object per process (a segmenter) should carry it in a form that loads once per process
(perception.segmenter.Segmenter does: a worker unpickling it for many videos loads the model once).
A failure in a worker is a QSRKError naming the video. Dask is optional: `pip install qsr-kinematics[dask]`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from contextlib import contextmanager

from qsr_kinematics.errors import QSRKError

DASK_HINT = "pip install qsr-kinematics[dask]"
CONNECT_SECONDS = 10  # a scheduler that does not answer within this is reported, not waited for


def check_parallel(jobs: int, scheduler=None, names: tuple[str, str] = ("jobs", "scheduler")) -> None:
    """Raise QSRKError, before any work, when jobs / scheduler make no sense together or Dask is missing;
    names: what the messages call the two (the CLI's flags)."""
    jobs_name, scheduler_name = names
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise QSRKError(f"{jobs_name}: expected an integer >= 1, got {jobs!r}")
    if scheduler is None:
        return
    distributed = import_distributed(scheduler_name)
    if isinstance(scheduler, distributed.Client) or scheduler == "local":
        return
    if not isinstance(scheduler, str) or "://" not in scheduler:
        raise QSRKError(f"{scheduler_name}: expected 'local', a scheduler address such as tcp://host:8786 or a "
                        f"distributed.Client, got {scheduler!r}")
    if jobs != 1:
        raise QSRKError(f"{jobs_name}: expected 1 with the scheduler {scheduler} (its cluster's workers run the "
                        f"videos), got {jobs}")


def import_distributed(name: str = "scheduler"):
    """The `distributed` module, or a one-line QSRKError (starting with `name`) saying how to install it."""
    try:
        import distributed
    except ImportError:
        raise QSRKError(f"{name}: Dask distributed is not installed; {DASK_HINT}") from None
    return distributed


def map_videos(func: Callable, videos: Iterable, jobs: int = 1, scheduler=None, progress: bool = True,
               desc: str = "videos") -> list:
    """[func(v) for v in videos], computed serially, in `jobs` processes or on Dask (see the module docstring);
    the results keep the videos' order. progress: a bar over videos (on a terminal only)."""
    videos = list(videos)
    check_parallel(jobs, scheduler)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(videos), unit="video", desc=desc, disable=None)  # disable=None: terminal only
    try:
        if scheduler is not None:
            return _dask_map(func, videos, jobs, scheduler, bar)
        if jobs == 1 or len(videos) <= 1:
            return _serial_map(func, videos, bar)
        return _process_map(func, videos, min(jobs, len(videos)), bar)
    finally:
        if bar is not None:
            bar.close()


def video_error(video, err: BaseException, where: str = "") -> QSRKError:
    """The QSRKError to raise for `err` met while working on `video`: its message names the video (once: the
    messages of a video's own files start with the file's path, hence the video's)."""
    message = str(err) if isinstance(err, QSRKError) else f"{type(err).__name__}: {err}"
    if message.startswith(str(video).rstrip("/") or str(video)):  # "data/v/" as given, "data/v/rgb/..." in messages
        return QSRKError(f"{message}{where}")
    return QSRKError(f"video {video}: {message}{where}")


def _serial_map(func, videos, bar) -> list:
    results = []
    for v in videos:
        try:
            results.append(func(v))
        except QSRKError as err:  # other exceptions are bugs: their traceback stays as it is
            raise video_error(v, err) from err
        if bar is not None:
            bar.update(1)
    return results


def _process_map(func, videos, processes: int, bar) -> list:
    import multiprocessing as mp
    from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    with ProcessPoolExecutor(processes, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(func, v) for v in videos]
        index = {f: i for i, f in enumerate(futures)}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_EXCEPTION)
            failed = [f for f in futures if f in done and f.exception() is not None]
            if failed:
                for f in pending:
                    f.cancel()
                err = failed[0].exception()
                video = videos[index[failed[0]]]
                if isinstance(err, BrokenProcessPool):
                    raise QSRKError(f"video {video}: the worker process running it died ({err})") from err
                raise video_error(video, err, " (in a worker process)") from err
            if bar is not None:
                bar.update(len(done))
        return [f.result() for f in futures]


@contextmanager
def _client(distributed, scheduler, workers: int):
    """A Client for `scheduler`: the given one (left open), a LocalCluster's, or one connected to an address."""
    if isinstance(scheduler, distributed.Client):
        yield scheduler
        return
    if scheduler == "local":
        # dashboard off: it needs bokeh and a free port, neither of which a batch run wants
        with distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                      dashboard_address=None) as cluster, distributed.Client(cluster) as client:
            yield client
        return
    try:
        client = distributed.Client(scheduler, timeout=CONNECT_SECONDS)
    except (OSError, TimeoutError) as err:
        raise QSRKError(f"scheduler: cannot connect to the Dask scheduler at {scheduler}: {err}") from None
    with client:
        yield client


def _dask_map(func, videos, jobs, scheduler, bar) -> list:
    distributed = import_distributed()
    with _client(distributed, scheduler, jobs) as client:
        # pure=False: every video is one task, even if two calls would hash alike
        futures = client.map(func, videos, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for future in distributed.as_completed(futures):
                if future.status == "error":
                    video = videos[index[future.key]]
                    raise video_error(video, future.exception(), " (on a Dask worker)") from future.exception()
                if bar is not None:
                    bar.update(1)
            return client.gather(futures)
        finally:
            client.cancel(futures)
