"""The shared core: what every stage may use and what imports no stage.

Camera conventions and camera helpers (``conventions``), Sim(3) alignment (``sim3``), image I/O
(``imageio``), atomic file helpers and fingerprints (``fsutil``), image metrics (``metrics``),
the error base (``errors``) and the strict dict-to-dataclass parser (``parse``).
"""
