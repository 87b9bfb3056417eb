"""`python -m components.simulator`: run the simulator component."""

from components.simulator.node import main

raise SystemExit(main())
