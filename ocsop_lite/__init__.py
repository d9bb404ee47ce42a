"""ocsop-lite: a complete, runnable, educational implementation of OC-SOP
(Cao & Behnke, "Enhancing Vision-Based 3D Semantic Occupancy Prediction by
Object-Centric Awareness").

Package map (one file per pipeline stage):
  config.py, classes.py, geometry.py        conventions and numbers
  data/                                     formats, synthetic world, torch Dataset
  model/                                    edd, lifting, unet3d, detector, nms, fusion, ocsop
  losses.py, training.py, evaluation.py     the three-stage schedule and the metrics
  viz.py, cli.py                            pictures and the command line
"""
__version__ = "0.1.0"
