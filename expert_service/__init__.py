"""The expert service: answers intervention requests (eq. 3's a_t^H) for any number of actors."""
