"""The agent's local image buffer D_image: a uint8 ring of recent camera images.

Its array is allocated zeroed, so the memory is only taken as images arrive; ``close`` gives it back when
nothing will read the images again."""

from __future__ import annotations

import numpy as np


class ImageBuffer:
    """FIFO of the last ``capacity`` images of shape (C,H,W), uint8, uniform sampling."""

    def __init__(self, capacity: int, image_shape: tuple[int, int, int]) -> None:
        self.capacity = int(capacity)
        self.images = np.zeros((self.capacity, *image_shape), dtype=np.uint8)
        self.head = 0
        self.size = 0
        self.added = 0
        """Images ever added: image n (counted from 0) is held while n >= added - size."""
        self.closed = False
        """Set by ``close``: nothing is held or kept any more (a frozen encoder needs no images)."""

    def __len__(self) -> int:
        return self.size

    def add(self, image: np.ndarray) -> None:
        if self.closed:
            self.added += 1
            return
        self.images[self.head] = image
        self.head = (self.head + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        self.added += 1

    def by_number(self, numbers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The images numbered ``numbers`` (as ``added`` counted them) that are still held, and which of
        ``numbers`` they are (a bool mask): what a learner kept onboard for the steps a batch samples."""
        numbers = np.asarray(numbers, np.int64)
        held = (numbers >= self.added - self.size) & (numbers < self.added) & (numbers >= 0)
        return self.images[numbers[held] % self.capacity], held

    def copy(self) -> ImageBuffer:
        """A buffer of its own holding the same images in the same places (so it samples the same ones)."""
        other = ImageBuffer.__new__(ImageBuffer)
        other.__dict__.update(self.__dict__)
        other.images = self.images[: self.size].copy() if self.size < self.capacity else self.images.copy()
        return other

    @classmethod
    def closed_like(cls, buffer: ImageBuffer) -> ImageBuffer:
        """A closed buffer (``close``) that goes on counting from ``buffer``'s ``added``; ``buffer`` is left as it
        was, for whoever still reads it (the pre-training burst)."""
        other = cls.__new__(cls)
        other.__dict__.update(buffer.__dict__)
        other.close()
        return other

    def close(self) -> None:
        """Free the images and keep none from now on; ``added`` goes on counting."""
        self.images = np.zeros((0, *self.images.shape[1:]), dtype=np.uint8)
        self.head = self.size = 0
        self.closed = True

    def sample(self, batch: int, rng: np.random.Generator) -> np.ndarray:
        if self.size == 0:
            raise ValueError("ImageBuffer.sample: buffer is empty")
        return self.images[rng.integers(0, self.size, size=batch)]

    def state_dict(self) -> dict:
        return {"images": self.images[: self.size].copy() if self.size < self.capacity
                else self.images.copy(), "head": self.head, "size": self.size, "added": self.added,
                "closed": self.closed}

    def load_state_dict(self, state: dict) -> None:
        n = state["size"]
        if state.get("closed", False):
            self.close()
        elif len(self.images) < self.capacity:  # opened again (a checkpoint taken before closing)
            self.images = np.zeros((self.capacity, *self.images.shape[1:]), dtype=np.uint8)
            self.closed = False
        self.images[:n] = state["images"][:n]
        self.head, self.size = int(state["head"]), int(n)
        # An older checkpoint has no count: number the held images so that image n sits at n % capacity.
        self.added = int(state.get("added", n if n < self.capacity else self.capacity + self.head))
