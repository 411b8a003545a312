"""Machine checks of Section III's claims: as printed in the paper, and as shipped.

- :mod:`.tuning`: the stability conditions of Proposition 2 / Remark 3 over the validity
  envelope for a given tuning (margin, binding constraint, admissible region);
- :mod:`.exact`: identities proven in sympy from the model's own definitions;
- :mod:`.report`: runs every claim, writes ``build/verify.json`` and ``build/verify.md``.
"""
