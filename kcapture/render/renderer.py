"""`Renderer`: draws primitives through the render worker process, restarting it when a frame
deadlocks; `check_renderer`: whether a headless renderer can start here. Filament runs on Vulkan;
on a machine without a GPU that is Mesa's llvmpipe from the Debian package mesa-vulkan-drivers."""

from __future__ import annotations

import ctypes
import logging
import sys

import numpy as np

from kcapture.errors import KcaptureError
from kcapture.render.offscreen import serve
from kcapture.render.scene import BACKGROUND, DEFAULT_SIZE, Primitive, RenderCamera, Spheres, pinhole
from kcapture.transforms import check_shape

log = logging.getLogger(__name__)


class RendererUnavailable(KcaptureError):
    """No headless renderer can start here; the message names the missing system package."""


class _VkInstanceCreateInfo(ctypes.Structure):
    _fields_ = [("sType", ctypes.c_int32), ("pNext", ctypes.c_void_p), ("flags", ctypes.c_uint32),
                ("pApplicationInfo", ctypes.c_void_p), ("enabledLayerCount", ctypes.c_uint32),
                ("ppEnabledLayerNames", ctypes.c_void_p), ("enabledExtensionCount", ctypes.c_uint32),
                ("ppEnabledExtensionNames", ctypes.c_void_p)]


def _vulkan_device_count(vulkan: ctypes.CDLL) -> int:
    """Physical devices the Vulkan loader finds (-1 when no instance can be created)."""
    instance = ctypes.c_void_p()
    info = _VkInstanceCreateInfo(sType=1)  # VK_STRUCTURE_TYPE_INSTANCE_CREATE_INFO
    if vulkan.vkCreateInstance(ctypes.byref(info), None, ctypes.byref(instance)) != 0:
        return -1
    try:
        count = ctypes.c_uint32(0)
        vulkan.vkEnumeratePhysicalDevices(instance, ctypes.byref(count), None)
        return int(count.value)
    finally:
        vulkan.vkDestroyInstance(instance, None)


def check_renderer() -> None:
    """Raise RendererUnavailable naming the missing Debian package when Filament's Vulkan backend
    would not start (it aborts the process instead of raising). Linux only; elsewhere Open3D picks
    its own backend."""
    if not sys.platform.startswith("linux"):
        return
    try:
        vulkan = ctypes.CDLL("libvulkan.so.1")
    except OSError:
        raise RendererUnavailable("no headless renderer: the Vulkan loader libvulkan.so.1 is missing "
                                  "(install the Debian package libvulkan1)") from None
    if _vulkan_device_count(vulkan) <= 0:
        raise RendererUnavailable("no headless renderer: Vulkan finds no device, not even the CPU one "
                                  "(install the Debian package mesa-vulkan-drivers)")


class Renderer:
    """Draws lists of primitives into pictures of one image size (width, height).

    Open3D's OffscreenRenderer runs in a worker process: Filament on Mesa's llvmpipe now and then
    deadlocks inside a frame (google/filament#9062), so a frame that takes longer than `timeout_s`
    restarts the worker and is drawn again (at most `retries` times).
    """

    def __init__(self, image_size: tuple[int, int] = DEFAULT_SIZE, timeout_s: float = 60.0,
                 retries: int = 3):
        check_renderer()
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.timeout_s, self.retries = float(timeout_s), int(retries)
        self._proc = None
        for attempt in range(self.retries + 1):
            try:
                self._start()
                break
            except (TimeoutError, EOFError, OSError) as e:
                self._stop()
                if attempt == self.retries:
                    raise RendererUnavailable(f"no headless renderer: Open3D's OffscreenRenderer did not "
                                              f"start ({type(e).__name__})") from None

    def _start(self) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=serve, args=(child, self.image_size), daemon=True)
        self._proc.start()
        child.close()
        self._answer(3 * self.timeout_s)  # start-up and warm-up

    def _answer(self, timeout_s: float):
        if not self._conn.poll(timeout_s):
            raise TimeoutError(f"no answer from the render worker in {timeout_s:.0f} s")
        kind, value = self._conn.recv()
        if kind == "error":
            raise RendererUnavailable(f"the render worker failed: {value}")
        return value

    def _stop(self) -> None:
        if self._proc is not None:
            self._proc.kill()
            self._proc.join(5)
            self._conn.close()
            self._proc = None

    def close(self) -> None:
        """Stop the worker process."""
        self._stop()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def render(self, primitives: list[Primitive], camera: RenderCamera,
               background=BACKGROUND) -> np.ndarray:
        """Draw the primitives seen by `camera`; returns the picture (height, width, 3) uint8 RGB."""
        if tuple(camera.image_size) != self.image_size:
            raise ValueError(f"camera image size {camera.image_size} differs from the renderer's "
                             f"{self.image_size}")
        if self._proc is None:
            raise ValueError("the renderer is closed")
        job = (list(primitives), camera, tuple(float(v) for v in background))
        attempt = 0
        while True:
            try:
                self._conn.send(job)
                return self._answer(self.timeout_s)
            except (TimeoutError, EOFError, OSError) as e:
                attempt += 1
                if attempt > self.retries:
                    raise RendererUnavailable(f"the renderer stalled {attempt} times ({e})") from None
                log.warning("render worker stalled (%s); restarting it", e)
                self._stop()
                self._start()

    def displayed_colours(self, colours, background=BACKGROUND) -> np.ndarray:
        """How colours (N, 3) in [0, 1] come out of the renderer (tone mapping) as (N, 3) uint8."""
        colours = check_shape(colours, (None, 3), "colours")
        n = len(colours)
        w, h = self.image_size
        camera = RenderCamera(pinhole((w, h), 60.0), np.eye(4))
        # Large discs side by side, 1 m in front of the camera; read each disc's centre pixel.
        cell = 2 * np.tan(np.radians(30.0)) * w / h / n
        centers = np.column_stack([(np.arange(n) - (n - 1) / 2) * cell, np.zeros(n), np.ones(n)])
        image = self.render([Spheres(centers, 0.3 * cell, colours)], camera, background)
        uv = np.rint(camera.project(centers)).astype(int)
        return image[uv[:, 1], uv[:, 0]]
