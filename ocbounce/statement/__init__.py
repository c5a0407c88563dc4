"""The statement: the cycle stated once in CasADi symbols (plant, cost terms, ball flight and
impact law, Eq 6 and the admissible impact times, sensing) and the formulation protocol.

Imports only the ground floor (:mod:`ocbounce.errors`, :mod:`ocbounce._validate`)."""
