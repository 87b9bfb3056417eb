"""`python -m components.vision`: run the vision component."""

from components.vision.node import main

raise SystemExit(main())
