import sys, numpy as np
a, b = np.load(sys.argv[1]), np.load(sys.argv[2])
print({k: float(np.max(np.abs(a[k] - b[k]))) for k in a.files})
