"""Make sure ManiSkill3 (SAPIEN) finds a Vulkan device, even on a CPU-only machine.

SAPIEN needs Vulkan even for state observations. On a machine without a GPU, Mesa's
software rasteriser lavapipe works (Mesa >= 23). We select it only when the user has not
configured a Vulkan driver and no NVIDIA GPU is present, and we never override a choice.
"""

from __future__ import annotations

import contextlib
import glob
import os
import shutil
import sys

from tasks.errors import EnvironmentProblem

ICD_DIRS = ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d")
INSTALL_HINT = (
    "install Mesa's lavapipe: `apt-get install mesa-vulkan-drivers libvulkan1` "
    "(Debian 12: add `-t bookworm-backports`; scripts/install.sh does this)"
)


def has_nvidia_gpu() -> bool:
    return os.path.exists("/proc/driver/nvidia/version") or shutil.which("nvidia-smi") is not None


def find_lavapipe_icd() -> str | None:
    for directory in ICD_DIRS:
        found = sorted(glob.glob(os.path.join(directory, "lvp_icd*.json")))
        if found:
            return found[0]
    return None


def ensure_vulkan() -> None:
    """Select lavapipe if needed; raise a one-line EnvironmentProblem if no Vulkan driver exists.

    This only reads the configuration; ``check_render_device`` tries the driver."""
    if os.environ.get("VK_ICD_FILENAMES") or os.environ.get("VK_DRIVER_FILES"):
        return
    if has_nvidia_gpu():
        return
    icd = find_lavapipe_icd()
    if icd is None:
        raise EnvironmentProblem(f"ManiSkill3 needs a Vulkan driver and none was found; {INSTALL_HINT}")
    os.environ["VK_ICD_FILENAMES"] = icd


def explain_vulkan_failure(error: Exception) -> EnvironmentProblem | None:
    """Turn SAPIEN's low-level render-device errors into one actionable line."""
    text = str(error)
    markers = ("rendering device", "physical device", "vk::", "Vulkan", "ErrorIncompatibleDriver")
    if any(m in text for m in markers):
        detail, hint = text.strip().splitlines()[0], INSTALL_HINT
        chosen = os.environ.get("VK_ICD_FILENAMES") or os.environ.get("VK_DRIVER_FILES")
        if chosen:  # a driver file chosen by the user (or by ensure_vulkan) that does not work
            detail += f"; driver file {chosen}"
            hint = f"point VK_ICD_FILENAMES at a working driver or unset it, or {INSTALL_HINT}"
        return EnvironmentProblem(f"no usable Vulkan device for ManiSkill3 ({detail}); {hint}")
    return None


def check_render_device(device) -> None:
    """Create a SAPIEN render system on ``device`` (a ``sapien.Device``), which is what every
    ManiSkill env does first: a missing or broken driver fails here in one line."""
    import sapien

    with _native_stderr_silenced():  # svulkan2 logs the same failure on several lines
        try:
            sapien.render.RenderSystem(device)
        except RuntimeError as error:
            raise (explain_vulkan_failure(error) or error) from None


@contextlib.contextmanager
def _native_stderr_silenced():
    """Send file descriptor 2 (where C++ libraries log) to /dev/null for a moment."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
