"""`python -m components.planner`: run the planner component."""

from components.planner.node import main

raise SystemExit(main())
