"""Compare two feature files row by row: prints JSON with the smallest cosine similarity and the
largest absolute difference. Reading mcr's .npy with numpy also checks the writer."""
import json
import sys

import numpy as np

a, b = np.load(sys.argv[1]), np.load(sys.argv[2])
if a.shape != b.shape or a.dtype != b.dtype:
    print(json.dumps({"error": f"shape/dtype {a.shape} {a.dtype} vs {b.shape} {b.dtype}"}))
    sys.exit(0)
a64, b64 = a.astype(np.float64), b.astype(np.float64)
cos = (a64 * b64).sum(1) / (np.linalg.norm(a64, axis=1) * np.linalg.norm(b64, axis=1))
print(json.dumps({"rows": int(a.shape[0]), "cosine_min": float(cos.min()),
                  "max_abs_diff": float(np.abs(a64 - b64).max()), "max_abs_ref": float(np.abs(a64).max())}))
