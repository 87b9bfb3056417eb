"""`python -m components.estimator`: run the estimator component."""

from components.estimator.node import main

raise SystemExit(main())
