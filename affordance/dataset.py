"""``python -m affordance.dataset stats DIR``: the dataset CLI (the format lives in
:mod:`affordance.data`)."""

from .data import main

if __name__ == "__main__":
    raise SystemExit(main())
