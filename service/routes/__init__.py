"""The gateway's routers, one per resource, collected in :data:`api_router`."""

from fastapi import APIRouter

from service.routes import classes, classify, health, metrics, model, train, view

api_router = APIRouter()
for _module in (classify, train, classes, model, health, metrics, view):
    api_router.include_router(_module.router)
