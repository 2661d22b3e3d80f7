"""guardrl: a learned, real-time safety guardrail in front of any frozen robot policy.

The pipeline (see ``DESIGN.md``): a task adapter computes safety geometry and the
feature vector φ(s); mixed-behaviour data are labelled with hard and soft costs; a
dual-head safety critic estimates Q_H and Q_S; a frozen nominal policy proposes
actions that the guardrail keeps, corrects or replaces.
"""

__version__ = "0.1.0"
