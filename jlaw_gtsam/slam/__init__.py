"""Classical pose-graph SLAM: g2o / TORO / City10000 files (``g2o``) and their batch and iSAM2 solves
(``posegraph``)."""
