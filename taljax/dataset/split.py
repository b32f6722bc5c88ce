"""The 9:1 split of a data set: blocks of time, each wholly on one side, and a word when a
recording is too short for the fraction asked."""

from __future__ import annotations

import math
import zlib

import numpy as np

from taljax.dataset.config import GUARD, DatasetConfig


def assign_split(segment: np.ndarray, kind: np.ndarray, tick_map: np.ndarray, cfg: DatasetConfig):
    """Per-tick ``(split, block)``: blocks of ``block_s`` with guard ticks between, a seeded
    ~``test_fraction`` of each kind's blocks in test, maps never shared across the split."""
    block_len = max(2, int(round(cfg.block_s * cfg.rate_hz)))
    block = np.full(len(segment), -1, np.int64)
    blocks = []  # (block id, kind, n transitions)
    starts = np.concatenate([[0], np.nonzero(np.diff(segment))[0] + 1])
    stops = np.concatenate([starts[1:], [len(segment)]])
    for a, b in zip(starts, stops):
        s = a
        while s < b:
            e = min(s + block_len, b)
            if e - s >= 2:
                block[s:e] = len(blocks)
                blocks.append((len(blocks), kind[s], e - s - 1))
            s = e + 1  # one guard tick between neighbouring blocks
    split = np.full(len(segment), GUARD, np.int8)
    test_blocks = set()
    for k in sorted({b[1] for b in blocks}):
        mine = [b for b in blocks if b[1] == k]
        rng = np.random.default_rng([cfg.seed, zlib.crc32(str(k).encode())])
        order = rng.permutation(len(mine))
        total = sum(b[2] for b in mine)
        got = 0
        for o in order:
            if got >= cfg.test_fraction * total or len(test_blocks & {b[0] for b in mine}) >= len(mine) - 1:
                break
            test_blocks.add(mine[o][0])
            got += mine[o][2]
    in_block = block >= 0
    split[in_block] = np.where(np.isin(block[in_block], list(test_blocks)), 1, 0)
    # A map seen from both sides would leak terrain from train to test: guard its test ticks.
    train_maps = set(np.unique(tick_map[split == 0]).tolist())
    leak = (split == 1) & np.isin(tick_map, list(train_maps))
    split[leak] = GUARD
    block[split == GUARD] = -1
    return split, block.astype(np.int32)


# A kind's test share above this many times the asked fraction: too few blocks of it to
# split as asked (a minute of driving is two 30 s blocks: one each side, a 1:1 split).
SPLIT_SHARE_SLACK = 2.0


def split_warnings(split_counts: dict, kinds: list[str], cfg: DatasetConfig) -> list[str]:
    """One line per terrain kind whose transitions split far from ``cfg.test_fraction``
    (blocks of ``cfg.block_s`` are the split's unit: a short recording has too few)."""
    out = []
    for k in kinds:
        n_train, n_test = split_counts["train"]["by_kind"].get(k, 0), split_counts["test"]["by_kind"].get(k, 0)
        n = n_train + n_test
        if n and (n_test == 0 or n_test / n > SPLIT_SHARE_SLACK * cfg.test_fraction):
            need = math.ceil(1 / cfg.test_fraction) * cfg.block_s / 60
            out.append(f"{k}: {n_train} train / {n_test} test transitions, not the {1 - cfg.test_fraction:.0%} / "
                       f"{cfg.test_fraction:.0%} asked: the split is by blocks of {cfg.block_s:g} s, and a kind "
                       f"needs about {need:g} minutes of driving for it")
    return out
