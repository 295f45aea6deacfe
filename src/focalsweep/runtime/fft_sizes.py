"""Fast FFT sizes: the smallest transform length at or above a size that a backend runs fast
(5-smooth for pocketfft and VkFFT, powers of two for reikna), and the largest prime factor that
decides VkFFT's path on a CPU."""

from __future__ import annotations

from ..errors import FFTError

BACKENDS = ("host", "vkfft", "reikna")


def next_smooth(n: int, primes: tuple[int, ...] = (2, 3, 5)) -> int:
    """Smallest m >= n whose prime factors are all in *primes*."""
    if n < 1:
        raise ValueError(f"FFT size must be >= 1, got {n}")
    m = n
    while True:
        r = m
        for p in primes:
            while r % p == 0:
                r //= p
        if r == 1:
            return m
        m += 1


def next_pow2(n: int) -> int:
    if n < 1:
        raise ValueError(f"FFT size must be >= 1, got {n}")
    return 1 << (n - 1).bit_length()


def fast_len(n: int, backend: str) -> int:
    """A fast transform length >= n for *backend* (powers of two for reikna, 5-smooth else)."""
    if backend == "reikna":
        return next_pow2(n)
    if backend in ("host", "vkfft"):
        return next_smooth(n)
    raise FFTError(f"unknown FFT backend {backend!r}; choose one of {BACKENDS}.")


def fast_shape(shape: tuple[int, int], backend: str) -> tuple[int, int]:
    return tuple(fast_len(int(n), backend) for n in shape)  # type: ignore[return-value]


VKFFT_CPU_MAX_PRIME = 13  # VkFFT's own radix kernels; above, its Rader/Bluestein path


def largest_prime(n: int) -> int:
    p, big = 2, 1
    while p * p <= n:
        while n % p == 0:
            big, n = p, n // p
        p += 1
    return max(big, n)
