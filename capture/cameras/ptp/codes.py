"""PTP codes used by hdrcap (ISO 15740; values as in libgphoto2 ``camlibs/ptp2/ptp.h``).

Operation codes L222-252, response codes L1115-1147, event codes L1243-1257,
device property codes L1937-1968, data types L1907-1932, object formats
L1539-1584; Canon EOS operations L366-556 and properties L2089-2289.
"""

from __future__ import annotations

# Container types (USB bulk containers)
CT_COMMAND, CT_DATA, CT_RESPONSE, CT_EVENT = 1, 2, 3, 4

# Operations
OC_GetDeviceInfo = 0x1001
OC_OpenSession = 0x1002
OC_CloseSession = 0x1003
OC_GetStorageIDs = 0x1004
OC_GetObjectHandles = 0x1007
OC_GetObjectInfo = 0x1008
OC_GetObject = 0x1009
OC_DeleteObject = 0x100B
OC_InitiateCapture = 0x100E
OC_GetDevicePropDesc = 0x1014
OC_GetDevicePropValue = 0x1015
OC_SetDevicePropValue = 0x1016
OC_GetPartialObject = 0x101B

# Canon EOS operations
OC_EOS_GetPartialObject = 0x9107
OC_EOS_SetDevicePropValueEx = 0x9110
OC_EOS_SetRemoteMode = 0x9114
OC_EOS_SetEventMode = 0x9115
OC_EOS_GetEvent = 0x9116
OC_EOS_TransferComplete = 0x9117
OC_EOS_PCHDDCapacity = 0x911A
OC_EOS_KeepDeviceOn = 0x911D
OC_EOS_RemoteReleaseOn = 0x9128
OC_EOS_RemoteReleaseOff = 0x9129

# Responses
RC_OK = 0x2001
RC_GeneralError = 0x2002
RC_SessionNotOpen = 0x2003
RC_InvalidTransactionID = 0x2004
RC_OperationNotSupported = 0x2005
RC_ParameterNotSupported = 0x2006
RC_IncompleteTransfer = 0x2007
RC_InvalidObjectHandle = 0x2009
RC_DevicePropNotSupported = 0x200A
RC_StoreFull = 0x200C
RC_AccessDenied = 0x200F
RC_DeviceBusy = 0x2019
RC_InvalidDevicePropFormat = 0x201B
RC_InvalidDevicePropValue = 0x201C
RC_InvalidParameter = 0x201D
RC_SessionAlreadyOpened = 0x201E
RC_TransactionCanceled = 0x201F

RESPONSE_NAMES = {
    RC_OK: "OK", RC_GeneralError: "GeneralError", RC_SessionNotOpen: "SessionNotOpen",
    RC_InvalidTransactionID: "InvalidTransactionID", RC_OperationNotSupported: "OperationNotSupported",
    RC_ParameterNotSupported: "ParameterNotSupported", RC_IncompleteTransfer: "IncompleteTransfer",
    RC_InvalidObjectHandle: "InvalidObjectHandle", RC_DevicePropNotSupported: "DevicePropNotSupported",
    RC_StoreFull: "StoreFull", RC_AccessDenied: "AccessDenied", RC_DeviceBusy: "DeviceBusy",
    RC_InvalidDevicePropFormat: "InvalidDevicePropFormat", RC_InvalidDevicePropValue: "InvalidDevicePropValue",
    RC_InvalidParameter: "InvalidParameter", RC_SessionAlreadyOpened: "SessionAlreadyOpened",
    RC_TransactionCanceled: "TransactionCanceled",
}

# Events
EC_CancelTransaction = 0x4001
EC_ObjectAdded = 0x4002
EC_DevicePropChanged = 0x4006
EC_CaptureComplete = 0x400D

# Standard device properties
DPC_FNumber = 0x5007
DPC_ExposureTime = 0x500D  # UINT32, units of 0.1 ms
DPC_ExposureProgramMode = 0x500E  # 1 = manual
DPC_ExposureIndex = 0x500F  # ISO
EXPOSURE_TIME_UNIT_S = 1e-4
FNUMBER_SCALE = 100.0
PROGRAM_MANUAL = 1

# Canon EOS properties
EOS_DPC_Aperture = 0xD101
EOS_DPC_ShutterSpeed = 0xD102
EOS_DPC_ISOSpeed = 0xD103
EOS_DPC_AvailableShots = 0xD11B
EOS_DPC_CaptureDestination = 0xD11C
EOS_CAPTUREDEST_PC = 4

# Canon EOS GetEvent record types
EOS_EC_ObjectAddedEx = 0xC181
EOS_EC_RequestObjectTransfer = 0xC186
EOS_EC_PropValueChanged = 0xC189
EOS_EC_AvailListChanged = 0xC18A

# Data types
DT_INT8, DT_UINT8, DT_INT16, DT_UINT16 = 0x1, 0x2, 0x3, 0x4
DT_INT32, DT_UINT32, DT_INT64, DT_UINT64 = 0x5, 0x6, 0x7, 0x8
DT_INT128, DT_UINT128 = 0x9, 0xA
DT_ARRAY = 0x4000
DT_STR = 0xFFFF

# Object formats
OFC_Association = 0x3001
OFC_EXIF_JPEG = 0x3801
OFC_TIFF = 0x380D
OFC_DNG = 0x3811
OFC_CANON_CR2 = 0xB103
OFC_CANON_CR3 = 0xB108

#: Formats whose objects are RAW files (DNG; Canon CR2 and CR3 — libgphoto2 ``ptp.h`` object formats).
RAW_FORMATS = frozenset({OFC_DNG, OFC_CANON_CR2, OFC_CANON_CR3})

# Vendor extension IDs
VENDOR_MICROSOFT = 0x6  # MTP; newer Canon EOS bodies report it (libgphoto2 rewrites it to Canon for USB 0x04A9)
VENDOR_NIKON = 0xA
VENDOR_CANON = 0xB
VENDOR_SONY = 0x11
USB_VENDOR_CANON = 0x04A9


def response_name(code: int) -> str:
    """``"DeviceBusy (0x2019)"`` style name of a response code."""
    name = RESPONSE_NAMES.get(code)
    return f"{name} (0x{code:04X})" if name else f"response 0x{code:04X}"
