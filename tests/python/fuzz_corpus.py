"""Writes the fuzz drivers' checkpoint seed: a tiny torch.save state_dict with a contiguous
tensor, a transposed (strided) view, a scalar and a half-precision tensor, so mutations reach
the zip reader, the pickle machine and the stride logic. Committed as
tests/fuzz_corpus/tiny_state_dict.pth; re-run to regenerate:

    .venv/bin/python tests/python/fuzz_corpus.py tests/fuzz_corpus
"""
import os
import sys

import torch


def main(out):
    torch.manual_seed(0)
    sd = {
        "conv1.weight": torch.arange(24, dtype=torch.float32).reshape(2, 3, 2, 2),
        "fc.weight": torch.randn(3, 2).t(),
        "bn1.num_batches_tracked": torch.tensor(3),
        "layer1.0.bn1.running_var": torch.ones(4, dtype=torch.float16),
    }
    torch.save(sd, os.path.join(out, "tiny_state_dict.pth"))


if __name__ == "__main__":
    main(sys.argv[1])
