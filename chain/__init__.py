"""The detection chain: everything between a decoded sample and a decision, with no transport and no
simulator in it. The live monitor (monitor/) and the closed-loop evaluation (training/) both run its
`detector.Detector`; the plant (plant_sim/) reads its drive model (drive.py)."""
