"""Machine checks of Section III's claims: as printed in the paper, and as shipped, for the
paper's pair or any declared model (N >= 1 actuators on one axis, a model file).

- :mod:`.tuning`: the stability conditions of Proposition 2 / Remark 3 over the validity
  envelope for a given tuning (margin, binding constraint, admissible region);
- :mod:`.exact`: identities proven in sympy from the model's own definitions;
- :mod:`.report`: runs every claim, writes ``build/verify.json`` and ``build/verify.md``;
  a claim that means nothing for the model is reported as not applicable
  (:func:`.claims.not_applicable`), never dropped.
"""
