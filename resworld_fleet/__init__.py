"""Running the service on one machine: the server launcher (``process``), the nginx
session router's config and process (``router``) and the fleet supervisor of store,
replicas and router (``supervisor``, ``resworld fleet``). Standard library and httpx
only; never on the request path.
"""
