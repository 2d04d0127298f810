"""The agent's local image buffer D_image: a preallocated uint8 ring of recent camera images."""

from __future__ import annotations

import numpy as np


class ImageBuffer:
    """FIFO of the last ``capacity`` images of shape (C,H,W), uint8, uniform sampling."""

    def __init__(self, capacity: int, image_shape: tuple[int, int, int]) -> None:
        self.capacity = int(capacity)
        self.images = np.zeros((self.capacity, *image_shape), dtype=np.uint8)
        self.head = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, image: np.ndarray) -> None:
        self.images[self.head] = image
        self.head = (self.head + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch: int, rng: np.random.Generator) -> np.ndarray:
        if self.size == 0:
            raise ValueError("ImageBuffer.sample: buffer is empty")
        return self.images[rng.integers(0, self.size, size=batch)]

    def state_dict(self) -> dict:
        return {"images": self.images[: self.size].copy() if self.size < self.capacity
                else self.images.copy(), "head": self.head, "size": self.size}

    def load_state_dict(self, state: dict) -> None:
        n = state["size"]
        self.images[:n] = state["images"][:n]
        self.head, self.size = int(state["head"]), int(n)
