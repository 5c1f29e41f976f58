"""Denoising filters (OpenCV) and the sharpness measure used to weight or skip blurred frames."""
from __future__ import annotations

import cv2
import numpy as np

from stages.geometry import grey

METHODS = ("none", "gaussian", "median", "bilateral", "nlmeans")


def denoise(img: np.ndarray, method: str = "gaussian", *, sigma: float = 0.8, ksize: int = 3,
            d: int = 5, sigma_color: float = 30.0, sigma_space: float = 5.0, h: float = 5.0,
            template: int = 7, search: int = 21) -> np.ndarray:
    """Filter a uint8 grey or BGR image.

    ``gaussian``: sigma (kernel from sigma); ``median``: odd ksize; ``bilateral`` (Tomasi & Manduchi 1998):
    d, sigma_color, sigma_space; ``nlmeans`` (Buades, Coll & Morel 2005, OpenCV's fast variant): h,
    template, search window.
    """
    if method == "none":
        return img
    if method == "gaussian":
        return cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)
    if method == "median":
        return cv2.medianBlur(img, ksize | 1)
    if method == "bilateral":
        return cv2.bilateralFilter(img, d, sigma_color, sigma_space)
    if method == "nlmeans":
        if img.ndim == 2:
            return cv2.fastNlMeansDenoising(img, None, h, template | 1, search | 1)
        return cv2.fastNlMeansDenoisingColored(img, None, h, h, template | 1, search | 1)
    raise ValueError(f"unknown denoise method {method!r}; methods are {', '.join(METHODS)}")


def sharpness(img: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image (Pech-Pacheco et al. 2000): higher is sharper."""
    lap = cv2.Laplacian(grey(img), cv2.CV_32F, ksize=3)
    return float(np.float64(lap.var()))
