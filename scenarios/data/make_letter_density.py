"""Writes letter_k.png, the density image of scenarios/image_density.toml (docs/model.md §8).

A bold capital K rendered by matplotlib on 128 × 128 pixels, blurred by a Gaussian of 2 pixels (so that
the agents see a smooth density), on a faint uniform floor (2% of the peak: agents that start where the
letter is not still feel the target). Run from this folder: ``python make_letter_density.py``.
"""

from pathlib import Path

import imageio.v3 as iio
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

SIZE = 128  # pixels per side
BLUR = 2.0  # pixels
FLOOR = 0.02  # of the peak


def letter(text: str = "K") -> np.ndarray:
    """The letter as an ink array in [0, 1], row 0 at the top (image orientation)."""
    fig = plt.figure(figsize=(1, 1), dpi=SIZE)
    fig.text(0.5, 0.5, text, fontsize=0.62 * SIZE, fontweight="bold", ha="center", va="center", family="DejaVu Sans")
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba(), dtype=float)
    plt.close(fig)
    return 1.0 - rgba[..., :3].mean(axis=2) / 255.0


def blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """A separable Gaussian blur (zero outside the image)."""
    r = int(np.ceil(4 * sigma))
    kernel = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    kernel /= kernel.sum()
    out = np.apply_along_axis(np.convolve, 0, image, kernel, mode="same")
    return np.apply_along_axis(np.convolve, 1, out, kernel, mode="same")


def main() -> None:
    ink = blur(letter(), BLUR)
    density = FLOOR + (1 - FLOOR) * ink / ink.max()
    iio.imwrite(Path(__file__).with_name("letter_k.png"), np.round(255 * density).astype(np.uint8))


if __name__ == "__main__":
    main()
