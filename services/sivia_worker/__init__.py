"""A SIVIA pool worker: solves chunks of horizon rounds for any vehicle (§VII-B, parallel SIVIA)."""
