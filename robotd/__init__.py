"""robotd: one per robot. Joins the chains it is invited to and bids with the allocator."""
