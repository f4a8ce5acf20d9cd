"""Embedded demonstrations of amf-selector on small, fully simulated problems.

:mod:`amf_selector.demo.integrator`
    The paper's didactic experiment: active fine-tuning of a Gaussian-process policy for a 2D
    point mass (double integrator) that must reach one of several goals on the unit circle.
    The pre-trained policy has seen only some goals; each round the selector (AMF, VTL, or the
    uniform / rebalance baselines) picks which goal an expert demonstrates next. Run it with
    ``python -m amf_selector.demo.integrator --out DIR``.
"""
