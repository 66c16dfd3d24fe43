"""Demo generation stops in one line when its workers cannot work (a real missing Vulkan driver,
a real killed worker), instead of respawning them and printing their tracebacks forever."""

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

MISSING_DRIVER = "/nonexistent/vulkan/icd.json"
BENCH = Path(sys.executable).with_name("bench")


def _run(args, tmp_path, timeout=120, **env):
    environ = dict(os.environ, BENCH_DATA=str(tmp_path / "data"), **env)
    start = time.time()
    try:
        out = subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=environ)
    except subprocess.TimeoutExpired as expired:  # the old pool respawned its workers forever
        pytest.fail(f"still running after {timeout} s; stderr so far: {(expired.stderr or b'')[-2000:]!r}")
    return out, time.time() - start


def _script(tmp_path, body):
    path = tmp_path / "generate.py"
    path.write_text(textwrap.dedent(body))
    return [sys.executable, str(path)]


def test_missing_vulkan_driver_is_one_line_before_any_worker(tmp_path):
    out, seconds = _run([str(BENCH), "demos", "maniskill/StackCube", "--num", "2", "--workers", "2"],
                        tmp_path, VK_ICD_FILENAMES=MISSING_DRIVER)
    assert out.returncode == 1, out.stderr  # an environment problem
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert "no usable Vulkan device" in lines[0] and MISSING_DRIVER in lines[0]
    assert "VK_ICD_FILENAMES" in lines[0], "says how to fix it"
    assert seconds < 60


WORKERS_WITHOUT_DRIVER = """
    import os
    import threading
    from concurrent.futures.process import _ExecutorManagerThread
    from tasks.demos import obtain
    from tasks.errors import EnvironmentProblem
    from tasks.maniskill import require_render_device

    if __name__ == "__main__":
        require_render_device()  # the parent has a working driver, its workers will not
        os.environ["VK_ICD_FILENAMES"] = {driver!r}
        try:
            obtain("maniskill/StackCube", num=4, workers=2, progress=False)
        except EnvironmentProblem as error:
            print("EnvironmentProblem:", error)
        # A pool manager thread still alive here races the exit hook for its wake-up pipe
        # (CPython 3.11: "OSError: Bad file descriptor" at exit, now and then).
        managers = [t for t in threading.enumerate() if isinstance(t, _ExecutorManagerThread)]
        print("manager threads left:", len(managers))
"""


def test_workers_that_cannot_start_stop_the_pool_in_one_line(tmp_path):
    out, seconds = _run(_script(tmp_path, WORKERS_WITHOUT_DRIVER.format(driver=MISSING_DRIVER)), tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("EnvironmentProblem: no usable Vulkan device"), out.stdout + out.stderr
    assert out.stdout.strip().splitlines()[1:] == ["manager threads left: 0"], out.stdout
    assert "Traceback" not in out.stderr and "svulkan2" not in out.stderr, out.stderr
    assert seconds < 90


KILLED_WORKER = """
    import io
    import multiprocessing as mp
    import os
    import signal
    import sys
    import threading

    from tasks.demos import obtain
    from tasks.errors import EnvironmentProblem

    first_demos = threading.Event()


    class Watch(io.TextIOBase):  # stderr, noting generate's first progress line
        def write(self, text):
            first_demos.set() if "kept" in text else None
            return sys.__stderr__.write(text)


    def kill_a_worker():  # while the workers are busy with seeds
        first_demos.wait()
        os.kill(mp.active_children()[0].pid, signal.SIGKILL)


    if __name__ == "__main__":
        sys.stderr = Watch()
        threading.Thread(target=kill_a_worker, daemon=True).start()
        try:
            obtain("maniskill/StackCube", num=10, workers=2, progress=True)
        except EnvironmentProblem as error:
            print("EnvironmentProblem:", error)
"""


def test_a_killed_worker_stops_the_pool_in_one_line(tmp_path):
    out, seconds = _run(_script(tmp_path, KILLED_WORKER), tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("EnvironmentProblem: a demo worker process for StackCube-v1 died"), \
        out.stdout + out.stderr
    assert "Traceback" not in out.stderr and "kept" in out.stderr, out.stderr
    assert seconds < 90
