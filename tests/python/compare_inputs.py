"""Compare two preprocessed encoder inputs ([N, 3, S, S], ImageNet-normalised .npy) pixel for
pixel in 8-bit units: prints JSON with the mean and the largest absolute difference, in 1/255."""
import json
import sys

import numpy as np

MEAN = np.array([0.485, 0.456, 0.406]).reshape(1, 3, 1, 1)
STD = np.array([0.229, 0.224, 0.225]).reshape(1, 3, 1, 1)
a, b = (np.load(p).astype(np.float64) for p in sys.argv[1:3])
if a.shape != b.shape:
    print(json.dumps({"error": f"shape {a.shape} vs {b.shape}"}))
    sys.exit(0)
d = np.abs((a - b) * STD) * 255.0
print(json.dumps({"mean": float(d.mean()), "max": float(d.max())}))
