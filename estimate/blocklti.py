"""Running a linear time-invariant recursion over whole blocks of samples, exactly.

The steady-state Kalman filter, its fixed-lag smoother's FIR and the RTS smoother's
backward pass are each a fixed linear recursion p(k+1) = Ā p(k) + Ḡ w(k); `BlockLti` runs one
over a whole frame with a dozen numpy calls and no per-sample Python.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
MAX_SUB_BLOCKS = 64
"""Sub-blocks per step of the block recursion (longer inputs are cut into such chunks)."""


class BlockLti:
    """Runs p(k+1) = Ā p(k) + Ḡ w(k), y(k) = C̄ p(k) + D̄ w(k) over whole blocks, exactly.

    The input is cut into sub-blocks of L samples. Within a sub-block the response is a
    lower block-triangular Toeplitz matrix of Markov parameters (C̄ Ā^(i-j-1) Ḡ, D̄ on the
    diagonal) applied to the inputs, plus the free response of its initial state
    (C̄ Ā^i p0). All the sub-blocks go through one matrix product; their initial states
    follow from one more (the states carried between sub-blocks form a block-triangular
    system of the same kind). No per-sample Python, a dozen numpy calls per block.
    """

    def __init__(
        self,
        Abar: FloatArray,
        Gbar: FloatArray,
        Cbar: FloatArray,
        Dbar: FloatArray,
        *,
        block: int = 50,
    ) -> None:
        self.Abar, self.Gbar, self.Cbar, self.Dbar = Abar, Gbar, Cbar, Dbar
        self.n, self.m = Gbar.shape
        self.q = Cbar.shape[0]
        self.L = int(block)
        L, n, m, q = self.L, self.n, self.m, self.q
        powers = [np.eye(n)]
        for _ in range(L):
            powers.append(Abar @ powers[-1])
        self._powers = np.array(powers)  # Ā^0 .. Ā^L
        # Markov parameters h[d] (q × m): h[0] = D̄, h[d] = C̄ Ā^(d-1) Ḡ.
        h = np.empty((L, q, m))
        h[0] = Dbar
        for d in range(1, L):
            h[d] = Cbar @ powers[d - 1] @ Gbar
        # Inputs are laid out channel-major within a sub-block: column c L + j.
        T = np.zeros((L, q, m, L))
        for d in range(L):
            for j in range(L - d):
                T[j + d, :, :, j] = h[d]
        Tt = T.reshape(L * q, m * L).T  # (m L, L q)
        # End state of a sub-block from its inputs: Σ_j Ā^(L-1-j) Ḡ w_j.
        S = np.stack([powers[L - 1 - j] @ Gbar for j in range(L)], axis=2)  # (n, m, L)
        self._S = S
        self._Tt = np.ascontiguousarray(Tt)
        free = np.concatenate([Cbar @ powers[i] for i in range(L)], axis=0)  # (L q, n)
        self._Ot = np.ascontiguousarray(free.T)
        self._AL = powers[L]
        self._two_level: dict[int, tuple[FloatArray, FloatArray]] = {}

    def _between_blocks(self, nb: int) -> tuple[FloatArray, FloatArray]:
        """(Φ, Ψ'): the start states of sub-blocks 0..nb (nb + 1 of them, the last being the
        end state) = Φ p0 + Ψ' w, w all the inputs of the nb sub-blocks (flattened as laid
        out). Φ = [Ā^(Lb)]; Ψ' = Ψ·blockdiag(S), Ψ lower block-triangular with Ā^(L(b-1-c))
        and S a sub-block's end state from its inputs. Cached per nb."""
        found = self._two_level.get(nb)
        if found is None:
            n, mL = self.n, self.m * self.L
            S = self._S.reshape(n, mL)
            powers = [np.eye(n)]
            for _ in range(nb):
                powers.append(self._AL @ powers[-1])
            Phi = np.concatenate(powers, axis=0)  # ((nb + 1) n, n)
            PsiS = np.zeros(((nb + 1) * n, nb * mL))
            for b in range(1, nb + 1):
                for c in range(b):
                    PsiS[b * n : (b + 1) * n, c * mL : (c + 1) * mL] = powers[b - 1 - c] @ S
            found = (np.ascontiguousarray(Phi), np.ascontiguousarray(PsiS))
            if len(self._two_level) < MAX_SUB_BLOCKS:
                self._two_level[nb] = found
        return found

    def run(self, p0: FloatArray, inputs: tuple[FloatArray, ...]) -> tuple[FloatArray, FloatArray]:
        """Outputs (N, q) and the state after the last sample, for the m input channels (each
        a 1-D array of N samples) from the state p0."""
        count = inputs[0].shape[0]
        chunk = MAX_SUB_BLOCKS * self.L
        if count <= chunk:
            return self._run(p0, inputs, count)
        parts = []
        p = np.asarray(p0, dtype=np.float64)
        for start in range(0, count, chunk):
            part = tuple(x[start : start + chunk] for x in inputs)
            Y, p = self._run(p, part, part[0].shape[0])
            parts.append(Y)
        return np.concatenate(parts), p

    def _run(
        self, p0: FloatArray, inputs: tuple[FloatArray, ...], N: int
    ) -> tuple[FloatArray, FloatArray]:
        L, q, n = self.L, self.q, self.n
        nb = -(-N // L)
        pad = nb * L - N
        if pad:
            inputs = tuple(np.concatenate([x, np.zeros(pad)]) for x in inputs)
        Wb = np.concatenate([x.reshape(nb, L) for x in inputs], axis=1)  # (nb, m L)
        Phi, PsiS = self._between_blocks(nb)
        starts = Phi @ p0 + PsiS @ Wb.reshape(-1)  # ((nb + 1) n,)
        Y = Wb @ self._Tt  # zero-state responses, (nb, L q)
        Y += starts[: nb * n].reshape(nb, n) @ self._Ot
        if pad:
            # The end state after the r real samples of the last sub-block.
            r = L - pad
            last = np.stack([x[(nb - 1) * L : (nb - 1) * L + r] for x in inputs])  # (m, r)
            tail = self._S[:, :, L - r :]  # (n, m, r)
            p_end = self._powers[r] @ starts[(nb - 1) * n : nb * n] + np.einsum(
                "imj,mj->i", tail, last
            )
        else:
            p_end = starts[nb * n :]
        return Y.reshape(nb * L, q)[:N], p_end
