"""A toy backend: the lqg backend under another name, whose controller plans on a 3 ms grid.

One file; ``@register_backend`` is its registration line. A backend whose capabilities
declare a controller (lqg's do) can plan the cycles of ``simulate`` and of a sweep
(``controller = "toy_lqg"``).
"""

from ocbounce.backends import register_backend
from ocbounce.backends.lqg import LQGBackend


@register_backend
class ToyLQG(LQGBackend):
    """The lqg backend; its controller's grid step is 3 ms (the paper's: 2 ms)."""

    name = "toy_lqg"
    description = "lqg with a 3 ms controller grid (an example backend)"

    def controller(self, problem, options=None, **kwargs):
        if options is None:
            kwargs.setdefault("dt", 0.003)
        return super().controller(problem, options, **kwargs)
